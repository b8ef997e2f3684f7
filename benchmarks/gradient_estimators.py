"""Bias, spread and cost of the resampling-gradient estimators against the exact Kalman gradient.

The model of :mod:`oldpf_td.gradient_check` (d_x = 3, d_y = 2, non-symmetric A, correlated Q,
non-diagonal C; A, C and the observation noise's log-scale learned). For each estimator, N and
T it runs ``--members`` independent bootstrap filters on one observation sequence and prints,
per parameter group, the mean cosine with the exact gradient, the ratio of the mean gradient's
norm to the exact norm (bias), the spread of the estimates relative to the exact norm
(variance), and the seconds per filter step relative to ``values`` at the same N and T, measured
in the same run. ``marginal`` evaluates N x N pairs a step (recomputed in the backward pass, so
its memory is that of ``values``): combinations above ``--max-pairs`` (N^2 T members) are
skipped and say so.

    python benchmarks/gradient_estimators.py                       # N = 100, 1000; T = 10, 50, 200
    python benchmarks/gradient_estimators.py --particles 100 --steps 10 --members 4
"""

from __future__ import annotations

import argparse
import time

import torch

from oldpf_td.gradient_check import PARAMETER_GROUPS, cosine, estimated_gradients, exact_gradient
from oldpf_td.gradient_check import simulate_observations as observations

ESTIMATORS = ("values", "stop_gradient", "marginal")


def _row(estimates: torch.Tensor, exact: torch.Tensor) -> str:
    cells = []
    for name, part in PARAMETER_GROUPS.items():
        g, e = estimates[:, part], exact[part]
        cos = cosine(g, e).mean().item()
        bias = (g.mean(0).norm() / e.norm()).item()
        spread = ((g - g.mean(0)).norm(dim=-1).mean() / e.norm()).item()
        cells.append(f"{name}: {cos:.2f} / {bias:.2f} / {spread:.2f}")
    return " | ".join(cells)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--particles", type=int, nargs="+", default=[100, 1000])
    parser.add_argument("--steps", type=int, nargs="+", default=[10, 50, 200])
    parser.add_argument("--members", type=int, default=8)
    parser.add_argument("--max-pairs", type=float, default=2e9, help="largest N^2 T members for marginal")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(
        f"threads {args.threads}; {args.members} filters each; cells: cosine / |mean| over |exact| / spread"
    )
    print("| T | N | estimator | s per step (x values) | " + " | ".join(PARAMETER_GROUPS) + " |")
    print("| --- | --- | --- | --- | " + " | ".join("---" for _ in PARAMETER_GROUPS) + " |")
    for steps in args.steps:
        y = observations(steps, seed=0)
        exact = exact_gradient(y)
        for n in args.particles:
            base = None
            for estimator in ESTIMATORS:
                if estimator == "marginal" and n * n * steps * args.members > args.max_pairs:
                    print(f"| {steps} | {n} | {estimator} | skipped: N^2 T members above --max-pairs | |")
                    continue
                torch.manual_seed(1)
                start = time.perf_counter()
                estimates = estimated_gradients(y, estimator, n, args.members)
                per_step = (time.perf_counter() - start) / steps
                base = per_step if estimator == "values" else base
                ratio = f"{per_step * 1e3:.2f} ms ({per_step / base:.1f}x)"
                print(f"| {steps} | {n} | {estimator} | {ratio} | {_row(estimates, exact)} |", flush=True)


if __name__ == "__main__":
    main()
