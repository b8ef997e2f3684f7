"""Eager against ``torch.compile`` for one flow's forward and backward at pre-training shapes.

    python benchmarks/flow_compile.py --members 50 --rows 1 10

Times a two-block conditional RealNVP (d = 5, context 5, hidden 32; the NF-DPF's flows) on
``members x rows x 100`` particles, forward and backward, eager and compiled (inductor,
``dynamic=False``), alternating and taking the best of ``--repeats`` means, in one process.
``--rows 1`` is a pre-training chunk of one trajectory per member, 10 the whole batch.
"""

from __future__ import annotations

import argparse
import time

import torch

from oldpf_td.modules.flows import realnvp


def _milliseconds(step, calls: int, repeats: int) -> float:
    """Best of ``repeats`` means of ``calls`` calls of ``step``, in milliseconds."""
    step()
    best = float("inf")
    for _ in range(repeats):
        started = time.perf_counter()
        for _ in range(calls):
            step()
        best = min(best, (time.perf_counter() - started) / calls * 1e3)
    return best


def _compare(members: int, rows: int, particles: int, calls: int, repeats: int) -> str:
    """One table row: eager and compiled milliseconds per forward and backward, compile seconds."""
    torch.manual_seed(0)
    flow = realnvp(5, 5, 2, (32,), ensemble_size=members, identity_init=False)
    z = torch.randn(members * rows, particles, 5, requires_grad=True)
    context = torch.randn(members * rows, 5)

    def step(module) -> None:
        x, log_det = module(z, context)
        (x.sum() + log_det.sum()).backward()

    compiled = torch.compile(flow, dynamic=False)
    started = time.perf_counter()
    step(compiled)
    compile_seconds = time.perf_counter() - started
    eager = _milliseconds(lambda: step(flow), calls, repeats)
    fused = _milliseconds(lambda: step(compiled), calls, repeats)
    return f"| {members} x {rows} x {particles} | {eager:.2f} | {fused:.2f} | {compile_seconds:.0f} |"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--members", type=int, default=50)
    parser.add_argument("--rows", type=int, nargs="+", default=[1, 10], help="streams per member")
    parser.add_argument("--particles", type=int, default=100)
    parser.add_argument("--calls", type=int, default=20)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {args.threads} thread(s), d = 5, context 5, hidden 32, 2 blocks")
    print("| members x rows x particles | eager ms | compiled ms | compile s |")
    print("| --- | --- | --- | --- |")
    for rows in args.rows:
        print(_compare(args.members, rows, args.particles, args.calls, args.repeats), flush=True)


if __name__ == "__main__":
    main()
