"""How the tracking reference (a bootstrap filter with the true online model) converges in N.

    python studies/reference_convergence.py --seeds 5 --steps 5000

Prints the pooled RMSE for each number of particles and process-noise inflation, on the
same streams and initial box as the learned filters of ``benchmarks/reproduce.py``.
"""

from __future__ import annotations

import argparse
import time

import torch

from oldpf_td.experiments.config_schema import TrackingExperimentConfig
from oldpf_td.experiments.registry import make_data
from oldpf_td.experiments.reproduction import optimal_reference_errors, seed_statistics


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--steps", type=int, default=5000)
    parser.add_argument("--variant", default="code")
    parser.add_argument("--particles", type=int, nargs="+", default=[1000, 3000, 10000])
    parser.add_argument("--inflation", type=float, nargs="+", default=[10.0, 30.0, 100.0])
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    experiment = TrackingExperimentConfig(variant=args.variant)
    data = make_data(experiment, list(range(args.seeds)), args.steps, 500, 50)
    print(f"runtime.threads={args.threads} seeds={args.seeds} steps={args.steps} variant={args.variant}")
    print("| particles | noise inflation | pooled RMSE | across seeds | worst seed | seconds |")
    print("| --- | --- | --- | --- | --- | --- |")
    for n in args.particles:
        for inflation in args.inflation:
            torch.manual_seed(0)
            tic = time.perf_counter()
            errors = optimal_reference_errors(data, args.variant, n, inflation)
            st = seed_statistics(errors)
            worst = errors.mean(1).max().item()
            seconds = time.perf_counter() - tic
            print(
                f"| {n} | {inflation:g} | {st['pooled_mean']:.1f} ± {st['pooled_std']:.1f} | "
                f"{st['seed_mean']:.1f} ± {st['seed_std']:.1f} | {worst:.1f} | {seconds:.0f} |",
                flush=True,
            )


if __name__ == "__main__":
    main()
