"""ESS-adaptive resampling that inverts the CDF only for the rows that resample, against the
scheme run on every row, timed in the same rounds.

    python benchmarks/adaptive_resampling.py [--threads 1] [--particles 1000 10000] [--steps 750]
                                             [--streams 1] [--rounds 5] [--scheme systematic]

A bootstrap filter of a 1-d stochastic-volatility model, a user's own model written to the
protocol (``x_t = mu + phi (x_{t-1} - mu) + sigma e``, ``y_t ~ N(0, exp(x_t))``), resampling
once the ESS falls below ``N / 2`` (the library's default), float32, no gradient, the fused step.
"skipped" is the library as it is (:func:`~oldpf_td.modules.resampling.scheme_indices`: the
uniforms drawn for every row, the CDF inverted only where a row resamples); "every row" runs
the scheme on every row of every step, as before. Both draw the same numbers and give the same
outputs to the bit (checked here, and in ``tests/test_resampling.py``). The implementations
alternate within each round, the figure is the median over rounds; the first round warms up.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import torch
from tensordict import TensorDict
from torch import nn

from oldpf_td import build_filter
from oldpf_td.modules import resampling

MU, PHI, SIGMA = -1.0, 0.95, 0.3


class Volatility(nn.Module):
    """``x_t = mu + phi (x_{t-1} - mu) + sigma e``."""

    state_dim = 1

    def sample(self, x_prev: torch.Tensor) -> torch.Tensor:
        return MU + PHI * (x_prev - MU) + SIGMA * torch.randn_like(x_prev)


class Returns(nn.Module):
    """``y_t ~ N(0, exp(x_t))``."""

    state_dim, obs_dim = 1, 1

    def log_prob(self, y: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        return (-0.5 * (y.unsqueeze(1) ** 2 * torch.exp(-x) + x + math.log(2 * math.pi))).squeeze(-1)


class StationaryPrior(nn.Module):
    state_dim = 1

    def sample(self, batch_size: int, num_particles: int) -> torch.Tensor:
        return MU + SIGMA / math.sqrt(1 - PHI**2) * torch.randn(batch_size, num_particles, 1)


def simulate(streams: int, steps: int, seed: int = 0) -> TensorDict:
    """Observations of the model, batch ``[B, T]``."""
    gen = torch.Generator().manual_seed(seed)
    x = MU + SIGMA / math.sqrt(1 - PHI**2) * torch.randn(streams, 1, generator=gen)
    ys = []
    for _ in range(steps):
        x = MU + PHI * (x - MU) + SIGMA * torch.randn(streams, 1, generator=gen)
        ys.append(torch.exp(0.5 * x) * torch.randn(streams, 1, generator=gen))
    return TensorDict({"observation": torch.stack(ys, 1)}, [streams, steps])


def timed(pf: nn.Module, stream: TensorDict, every_row: bool) -> tuple[float, TensorDict]:
    """Seconds of one filter pass (seeded) and its outputs; ``every_row`` disables the skip."""
    split = resampling._SPLIT_SCHEMES
    if every_row:
        resampling._SPLIT_SCHEMES = {}
    try:
        with torch.no_grad():
            started = time.perf_counter()
            outputs, _ = pf.filter(stream, generator=torch.Generator().manual_seed(1))
            return time.perf_counter() - started, outputs
    finally:
        resampling._SPLIT_SCHEMES = split


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--particles", type=int, nargs="+", default=[1000, 10000])
    parser.add_argument("--steps", type=int, default=750)
    parser.add_argument("--streams", type=int, default=1)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--scheme", default="systematic", choices=["multinomial", "stratified", "systematic"])
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    stream = simulate(args.streams, args.steps)
    print(
        f"threads {args.threads}; B = {args.streams}, T = {args.steps}, {args.scheme}, ESS < N/2; ms per step"
    )
    print("| N | resampled steps | every row | skipped | ratio |")
    print("| --- | --- | --- | --- | --- |")
    for n in args.particles:
        pf = build_filter(
            dynamics=Volatility(),
            measurement=Returns(),
            prior=StationaryPrior(),
            num_particles=n,
            resampler=args.scheme,
        )
        seconds: dict[bool, list[float]] = {False: [], True: []}
        for round_index in range(args.rounds + 1):
            results = {every_row: timed(pf, stream, every_row) for every_row in (True, False)}
            if round_index:
                for every_row, (elapsed, _) in results.items():
                    seconds[every_row].append(elapsed)
        full, skipped = results[True][1], results[False][1]
        if not (full == skipped).all():
            raise AssertionError("the skipped and the every-row filter differ")
        rate = skipped["resampled"].float().mean().item()
        per_step = {k: 1e3 * statistics.median(v) / args.steps for k, v in seconds.items()}
        print(
            f"| {n:,} | {rate:.1%} | {per_step[True]:.3f} | {per_step[False]:.3f} | "
            f"{per_step[False] / per_step[True]:.2f} |"
        )


if __name__ == "__main__":
    main()
