"""Time (and optionally profile) supervised pre-training steps of many seeds at once.

    python benchmarks/pretrain_speed.py --members 50 --dim 5 --rounds 3
    python benchmarks/pretrain_speed.py --experiment tracking --members 50
    python benchmarks/pretrain_speed.py --members 50 --chunk-sizes 1 2 5 --kernels fast
    python benchmarks/pretrain_speed.py --members 50 --compile
    python benchmarks/pretrain_speed.py --converged --rounds 3 [--against ../baseline]

Builds the reproduction's LGSSM (or tracking) NF-DPF for ``--members`` seeds in one ensemble
and times pre-training steps (a mini-batch of 10 trajectories of 50 steps per member,
N = 100) for each gradient-accumulation ``chunk_size`` and each choice of network kernels
(:mod:`oldpf_td.modules.mlp_kernels`: ``fast``, the hand-written MLP passes, and
``reference``, the layer-by-layer arithmetic the library had before them), alternating
the choices in each of ``--rounds`` rounds on the same machine; ``--compile`` adds each kernel
choice with the filter's step through ``torch.compile`` (``compile_step=True``). Each run starts
from the same seed and takes ``--steps`` steps; its first step (memory warm-up, and compiling)
is not timed. It prints the median seconds per step, the trajectories per second (members x 10
/ seconds), the ratio to the first row's (the first chunk size's first choice) and the median
seconds of the untimed first steps, then the process's peak resident memory (one figure for all
the runs: they share the process).
``--profile`` prints the ``torch.profiler`` operator table of two more steps of the last choice
(with ``--compile``, the last kernels compiled).

``--converged`` times the main job's pre-training instead (``examples/online_tracking.py`` on
its defaults: the converged profile, the likelihood objective, one filter, 900 steps), eager,
with ``filter.compile_step=true`` and with that and ``optimizer.fused=true``, each choice in a
fresh process per round that pre-trains twice and times the second run (the first, with its
compiling, is printed beside it); ``--against DIR`` adds the eager run of the library in ``DIR``
(a checkout of an earlier commit, ``git worktree add DIR <commit>``) in the same rounds, the
ratio's reference. Beside the ratio of the medians it prints the range of the ratios within a
round (each choice against the first one of the same round: this shared machine's speed drifts
by a quarter over minutes, which the paired ratios mostly cancel).
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch
from omegaconf import OmegaConf

from oldpf_td.experiments.filters_from_config import make_filter
from oldpf_td.experiments.registry import make_data
from oldpf_td.modules.mlp_kernels import KERNELS, network_kernels
from oldpf_td.offline import pretrain
from oldpf_td.optim import make_optimizer
from oldpf_td.runtime import configure_cpu

BATCH = 10


def _step_seconds(data, chunk_size: int, kernels: str, compile_step: bool = False) -> list[float]:
    """Seconds of each pre-training step over ``data`` (one epoch), the first one first."""
    torch.manual_seed(0)
    pf = make_filter(data, OmegaConf.load("configs/filter/nf.yaml"), 100)
    pf.compile_step = compile_step
    optimizer = make_optimizer(pf.parameters(), lr=0.002)
    stamps = [time.perf_counter()]
    with network_kernels(kernels):
        pretrain(
            pf,
            data.pretrain,
            optimizer,
            batch_size=BATCH,
            ensemble_size=data.ensemble_size,
            chunk_size=chunk_size,
            callback=lambda step, loss: stamps.append(time.perf_counter()),
        )
    return [b - a for a, b in itertools.pairwise(stamps)]


def _converged_seconds(overrides: list[str]) -> list[tuple[float, int]]:
    """Seconds and steps of two runs of the main job's pre-training in this process (the library
    on ``sys.path``), each from the same seed, the data simulated outside the timing."""
    from hydra import compose, initialize_config_dir

    import oldpf_td.experiments.run_pretraining as pretraining
    from oldpf_td.experiments.config_schema import register_configs

    register_configs()
    configure_cpu(1)
    configs = Path.cwd() / "configs"  # the timed tree's own
    with initialize_config_dir(config_dir=str(configs), version_base="1.3"):
        cfg = compose("online_tracking", overrides=["logger=none", *overrides])
    seconds, untimed = [], pretraining.pretrain

    def timed(*args, **kwargs):
        started = time.perf_counter()
        losses = untimed(*args, **kwargs)
        seconds.append((time.perf_counter() - started, len(losses)))
        return losses

    pretraining.pretrain = timed
    for _ in range(2):
        pretraining.pretrained_filter(cfg)
    return seconds


def _converged_table(rounds: int, against: str | None) -> None:
    """The main job's pre-training, eager and compiled (and ``against``'s eager), alternating."""
    here = str(Path(__file__).resolve().parents[1])
    compiled = ["filter.compile_step=true"]
    choices = {
        "this tree, eager": (here, []),
        "this tree, compiled": (here, compiled),
        "this tree, compiled, fused optimiser": (here, [*compiled, "optimizer.fused=true"]),
    }
    if against is not None:
        choices = {"--against tree, eager": (str(Path(against).resolve()), []), **choices}
    seconds: dict[str, list[list[float]]] = {name: [] for name in choices}
    script = str(Path(__file__).resolve())
    for _ in range(rounds):
        for name, (tree, overrides) in choices.items():
            env = {**os.environ, "PYTHONPATH": tree, "OMP_NUM_THREADS": "1"}
            command = [sys.executable, script, "--converged-worker", json.dumps(overrides)]
            done = subprocess.run(command, env=env, cwd=tree, capture_output=True, text=True, check=True)
            (first_run, steps), (second_run, _) = json.loads(done.stdout.strip().splitlines()[-1])
            seconds[name].append([first_run, second_run])
    print(f"torch {torch.__version__}, one thread; the main job's pre-training ({steps} steps)", end="")
    print(f", {rounds} rounds")
    columns = ["tree, step", "s (median of the second runs)", "steps / s", "ratio", "ratio per round"]
    print("| " + " | ".join([*columns, "first run (s)"]) + " |")
    print("| --- | --- | --- | --- | --- | --- |")
    reference = next(iter(seconds.values()))
    first = statistics.median(runs[1] for runs in reference)
    for name, runs in seconds.items():
        median = statistics.median(run[1] for run in runs)
        paired = [base[1] / run[1] for base, run in zip(reference, runs, strict=True)]
        cells = [name, f"{median:.2f}", f"{steps / median:.0f}", f"{first / median:.2f}"]
        cells += [f"{min(paired):.2f}-{max(paired):.2f}", f"{statistics.median(run[0] for run in runs):.2f}"]
        print("| " + " | ".join(cells) + " |", flush=True)


def main() -> None:
    if sys.argv[1:2] == ["--converged-worker"]:
        print(json.dumps(_converged_seconds(json.loads(sys.argv[2]))))
        return
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--members", type=int, default=50)
    parser.add_argument("--experiment", choices=["lgssm", "tracking"], default="lgssm")
    parser.add_argument("--dim", type=int, default=5, help="state dimension of the LGSSM")
    parser.add_argument("--steps", type=int, default=3, help="steps per run (the first is not timed)")
    parser.add_argument("--rounds", type=int, default=3, help="runs of every choice, alternating")
    parser.add_argument("--chunk-sizes", type=int, nargs="+", default=[2])
    parser.add_argument("--kernels", nargs="+", choices=KERNELS, default=list(KERNELS))
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--compile", action="store_true", help="also each kernel choice with compile_step")
    parser.add_argument("--profile", action="store_true")
    parser.add_argument("--converged", action="store_true", help="the main job's pre-training instead")
    parser.add_argument("--against", help="with --converged: an earlier checkout, timed eager")
    args = parser.parse_args()
    if args.converged:
        _converged_table(args.rounds, args.against)
        return
    if args.steps < 2:
        parser.error("--steps must be at least 2 (the first step of a run is not timed)")
    configure_cpu(args.threads)
    experiment = OmegaConf.create({"name": args.experiment, "d": args.dim, "variant": "code"})
    data = make_data(experiment, list(range(args.members)), 10, args.steps * BATCH, 50)
    shape = f"d={args.dim}" if args.experiment == "lgssm" else "tracking"
    print(
        f"torch {torch.__version__}, threads={args.threads}, members={args.members}, {shape}, N=100, "
        f"batch {BATCH} x 50 steps per member; {args.rounds} rounds of {args.steps - 1} timed steps"
    )
    print("| chunk | kernels | step | s / step (median) | trajectories / s | ratio | first step (s) |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    choices = [
        (kernels, compiled) for compiled in (False, True)[: 1 + args.compile] for kernels in args.kernels
    ]
    for chunk_size in args.chunk_sizes:
        seconds: dict[tuple[str, bool], list[float]] = {choice: [] for choice in choices}
        firsts: dict[tuple[str, bool], list[float]] = {choice: [] for choice in choices}
        for _ in range(args.rounds):
            for kernels, compiled in choices:
                first_step, *steps = _step_seconds(data, chunk_size, kernels, compiled)
                seconds[kernels, compiled] += steps
                firsts[kernels, compiled].append(first_step)
        if chunk_size == args.chunk_sizes[0]:
            first = statistics.median(seconds[choices[0]])
        for (kernels, compiled), times in seconds.items():
            median = statistics.median(times)
            rate = args.members * BATCH / median
            cells = [chunk_size, kernels, "compiled" if compiled else "eager", f"{median:.2f}", f"{rate:.1f}"]
            cells += [f"{first / median:.2f}", f"{statistics.median(firsts[kernels, compiled]):.1f}"]
            print("| " + " | ".join(map(str, cells)) + " |", flush=True)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    print(f"peak resident memory of the process (all runs): {peak:.2f} GiB")
    if args.profile:
        from torch.profiler import ProfilerActivity, profile

        one = make_data(experiment, list(range(args.members)), 10, 2 * BATCH, 50)
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            _step_seconds(one, args.chunk_sizes[0], *choices[-1])
        print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=25))


if __name__ == "__main__":
    main()
