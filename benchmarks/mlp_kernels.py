"""Time one flow network (an ensemble tanh MLP) under both network kernels, side by side.

    OMP_NUM_THREADS=1 python benchmarks/mlp_kernels.py --rounds 5
    OMP_NUM_THREADS=1 python benchmarks/mlp_kernels.py --primitives


The MLP of a coupling block of the reproduction's NF-DPF (8 inputs: 3 coordinates and a
5-wide context, hidden (32,), 4 outputs) on ``members x rows`` input rows, forward without
gradient and forward + backward, with the ``reference`` kernels (layer by layer) and the
``fast`` ones (:mod:`oldpf_td.modules.mlp_kernels`), alternating in each round; ``MIN_ROWS``
is lowered to 1 so that the fast passes run at every size. Microseconds per call, median over
rounds, and the ratio reference / fast.

``--primitives`` times instead the operations the fast kernels change, at the reproduction's
pre-training size (50 members x 200 rows, 32 hidden units, 4 outputs, 5 inputs): ``tanh``
against ``sigmoid`` on the hidden layer, and each product as written layer by layer against
its transposed form.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from oldpf_td.modules import nets
from oldpf_td.modules.mlp_kernels import KERNELS, network_kernels
from oldpf_td.runtime import configure_cpu

SIZES = [(None, 100), (None, 1000), (5, 100), (10, 1000), (50, 200), (50, 1000)]


def _microseconds(call, repeats: int) -> float:
    call()
    started = time.perf_counter()
    for _ in range(repeats):
        call()
    return (time.perf_counter() - started) / repeats * 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--primitives", action="store_true", help="time the changed operations alone")
    args = parser.parse_args()
    configure_cpu(args.threads)
    if args.primitives:
        _primitives(args.rounds)
        return
    nets.MIN_ROWS = 1
    print(f"torch {torch.__version__}, threads={args.threads}, median of {args.rounds} rounds, microseconds")
    print("| members | rows each | pass | reference | fast | ratio |")
    print("| --- | --- | --- | --- | --- | --- |")
    for members, rows in SIZES:
        mlp = nets.MLP(8, 4, hidden=(32,), ensemble_size=members)
        x = torch.randn(members or 1, rows, 8, requires_grad=True)
        repeats = max(5, 200_000 // ((members or 1) * rows))
        for name, call in (("fwd", _forward(mlp, x)), ("fwd+bwd", _backward(mlp, x))):
            times: dict[str, list[float]] = {kernels: [] for kernels in KERNELS}
            for _ in range(args.rounds):
                for kernels in ("reference", "fast"):
                    with network_kernels(kernels):
                        times[kernels].append(_microseconds(call, repeats))
            reference, fast = (statistics.median(times[k]) for k in ("reference", "fast"))
            cells = [members or 1, rows, name, f"{reference:.0f}", f"{fast:.0f}", f"{reference / fast:.2f}"]
            print("| " + " | ".join(map(str, cells)) + " |", flush=True)


def _primitives(rounds: int) -> None:
    """The changed operations alone: median microseconds of ``rounds`` timings of 50 calls."""
    members, rows, width, outputs, inputs = 50, 200, 32, 4, 5
    gen = torch.Generator().manual_seed(0)
    hidden = torch.randn(members, rows, width, generator=gen)
    x = torch.randn(members, rows, inputs, generator=gen)
    w_in = torch.randn(members, width, inputs, generator=gen)
    w_out = torch.randn(members, outputs, width, generator=gen)
    cases = {
        "hidden activation": (lambda: torch.tanh(hidden), lambda: torch.sigmoid(hidden)),
        "output layer h W^T": (lambda: torch.bmm(hidden, w_out.mT), lambda: torch.bmm(w_out, hidden.mT).mT),
        "weight gradient g^T x": (lambda: torch.bmm(hidden.mT, x), lambda: torch.bmm(x.mT, hidden).mT),
        "input gradient g W": (lambda: torch.bmm(hidden, w_in), lambda: torch.bmm(w_in.mT, hidden.mT).mT),
    }
    print(f"torch {torch.__version__}, {members} x {rows} rows, median of {rounds} rounds, microseconds")
    print("| operation | layer by layer | fast kernels' form | ratio |")
    print("| --- | --- | --- | --- |")
    for name, (reference, fast) in cases.items():
        times = [[_microseconds(call, 50) for call in (reference, fast)] for _ in range(rounds)]
        slow, quick = (statistics.median(t[i] for t in times) for i in (0, 1))
        print(f"| {name} | {slow:.0f} | {quick:.0f} | {slow / quick:.2f} |", flush=True)


def _forward(mlp: nets.MLP, x: torch.Tensor):
    def call() -> None:
        with torch.no_grad():
            mlp(x)

    return call


def _backward(mlp: nets.MLP, x: torch.Tensor):
    def call() -> None:
        mlp(x).sum().backward()

    return call


if __name__ == "__main__":
    main()
