"""A peer library timed from another Python environment: one JSON request a line on its standard
input, one JSON reply a line on its output (``benchmarks/peer_speed.py``).

The peer runs as a long-lived subprocess of the benchmark, so its rounds alternate with the
library's in the same minutes of a shared machine, and its environment (``particles`` needs
numpy < 2) stays apart from the library's. Standard library only: both sides import it.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

#: One thread for every numerical library a peer might use.
ONE_THREAD = {
    name: "1" for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS")
}


def serve(handle: Callable[[dict], dict]) -> None:
    """Answer each request line on standard input with ``handle(request)`` as one JSON line."""
    print(json.dumps({"ready": True}), flush=True)
    for line in sys.stdin:
        if line.strip():
            print(json.dumps(handle(json.loads(line))), flush=True)


class Worker:
    """A peer's script running under ``python`` (another environment's interpreter).

    Args:
        python: the interpreter of the peer's environment.
        script: the worker script (it calls :func:`serve`).
        config: passed to the script as its one argument, in JSON.
    """

    def __init__(self, python: str, script: Path, config: dict) -> None:
        env = {**os.environ, **ONE_THREAD}
        env.pop("PYTHONPATH", None)  # the peer's environment sees none of the library's
        self.process = subprocess.Popen(
            [python, str(script), json.dumps(config)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            env=env,
        )
        ready = self._reply()
        if not ready.get("ready"):
            raise RuntimeError(f"{script.name} did not start: {ready}")

    def _reply(self) -> dict:
        line = self.process.stdout.readline()
        if not line:
            raise RuntimeError(f"the peer worker exited with code {self.process.wait()}")
        return json.loads(line)

    def request(self, **request: object) -> dict:
        """Send one request; return the worker's reply."""
        self.process.stdin.write(json.dumps(request) + "\n")
        self.process.stdin.flush()
        return self._reply()

    def close(self) -> None:
        self.process.stdin.close()
        self.process.wait(timeout=60)
