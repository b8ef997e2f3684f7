"""Time (and optionally profile) supervised pre-training steps of many seeds at once.

    python benchmarks/pretrain_speed.py --members 50 --dim 5 --chunk-sizes 1 2 5 [--profile]
    python benchmarks/pretrain_speed.py --experiment tracking --members 50 --chunk-sizes 2

Builds the reproduction's LGSSM (or tracking) filter for ``--members`` seeds in one ensemble and times
``--steps`` pre-training steps (batch 10 trajectories of 50 steps per member, N = 100) for
each gradient-accumulation ``chunk_size``, with the process's peak resident memory so far.
``--profile`` prints the ``torch.profiler`` operator table of one more step.
"""

from __future__ import annotations

import argparse
import resource
import time

import torch
from omegaconf import OmegaConf

from oldpf_td.experiments import make_data, make_filter
from oldpf_td.training import make_optimizer, pretrain

BATCH = 10


def _pretrain(data, chunk_size: int) -> float:
    """Seconds per pre-training step over ``data`` (one epoch) with ``chunk_size``."""
    pf = make_filter(data, OmegaConf.load("configs/filter/nf.yaml"), 100)
    optimizer = make_optimizer(pf.parameters(), lr=0.002)
    started = time.perf_counter()
    losses = pretrain(
        pf,
        data.pretrain,
        optimizer,
        batch_size=BATCH,
        ensemble_size=data.ensemble_size,
        chunk_size=chunk_size,
    )
    return (time.perf_counter() - started) / len(losses)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--members", type=int, default=50)
    parser.add_argument("--experiment", choices=["lgssm", "tracking"], default="lgssm")
    parser.add_argument("--dim", type=int, default=5, help="state dimension of the LGSSM")
    parser.add_argument("--steps", type=int, default=5, help="timed pre-training steps per chunk size")
    parser.add_argument("--chunk-sizes", type=int, nargs="+", default=[1, 2, 5])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--profile", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    experiment = OmegaConf.create({"name": args.experiment, "d": args.dim, "variant": "code"})
    data = make_data(experiment, list(range(args.members)), 10, args.steps * BATCH, 50)
    shape = f"d={args.dim}" if args.experiment == "lgssm" else "tracking"
    print(f"threads={args.threads} members={args.members} {shape} N=100, {args.steps} steps each")
    for chunk_size in args.chunk_sizes:
        seconds = _pretrain(data, chunk_size)
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
        print(
            f"chunk_size={chunk_size}: {seconds:.2f} s per step, peak RSS so far {peak:.2f} GiB", flush=True
        )
    if args.profile:
        from torch.profiler import ProfilerActivity, profile

        one = make_data(experiment, list(range(args.members)), 10, BATCH, 50)
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            _pretrain(one, args.chunk_sizes[0])
        print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=15))


if __name__ == "__main__":
    main()
