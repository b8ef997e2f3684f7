"""Run the project's scripts as a reader would, in subprocesses, for the tests that check their
run folders (``test_configs.py``, ``test_reproduction.py``)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path


def run_together(
    commands: dict[str, list[str]], cwd: Path, env: dict[str, str], timeout: float
) -> dict[str, subprocess.CompletedProcess]:
    """Start every command (a script and its arguments, run by this interpreter) at once and wait
    for all of them; a command still running after ``timeout`` seconds is killed.

    Args:
        commands: name -> the script's path and its arguments.
        cwd: the folder the scripts run in.
        env: their environment.
        timeout: seconds each may take, counted from when the waiting for it begins.

    Returns:
        name -> the finished process, with its text output.
    """
    running = {
        name: subprocess.Popen(
            [sys.executable, *command],
            cwd=cwd,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for name, command in commands.items()
    }
    done = {}
    for name, process in running.items():
        try:
            stdout, stderr = process.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            process.kill()
            stdout, stderr = process.communicate()
        done[name] = subprocess.CompletedProcess(process.args, process.returncode, stdout, stderr)
    return done
