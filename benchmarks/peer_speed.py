"""The library against two peer libraries on models of their own kind, timed in the same rounds.

    python benchmarks/peer_speed.py sv --particles-python PYTHON [--particles 1000 10000] [--steps 750]
                                       [--rounds 7] [--compile]
    python benchmarks/peer_speed.py lgssm --pydpf-python PYTHON [--streams 1 64] [--steps 200]
                                          [--rounds 7] [--compile]

``sv``: a bootstrap filter of a 1-d stochastic-volatility model written to the protocol as a user
would (``benchmarks/adaptive_resampling.py``'s ``Volatility``, ``Returns`` and ``StationaryPrior``:
plain ``sample`` and ``log_prob``), one stream, systematic resampling once the ESS falls below
``N / 2``, float32, no gradient, against N. Chopin's ``particles`` 0.4 (numpy, its own
``StochVol`` model, the same parameters and series, float64) and a hand-written torch floor of
the same filter. The library runs with all its per-step outputs (the default) and with the three
that ``particles`` records by default (log-evidence, ESS, resampling flags); ``--compile`` adds
its fused step compiled, 10 steps a compiled call (all outputs). Ratios are to ``particles``.
``particles`` weighs the first observation at ``x_0`` and the library at ``x_1 = f(x_0)``
(``docs/model-protocol.md``): both weigh ``T`` observations, so the cost per step compares.

``lgssm``: the paper's linear Gaussian model at d = 5 (``lgssm_params(5)``), N = 100, multinomial
resampling at every step, float32, one and 64 streams, forward and forward+backward (the summed
log-evidence differentiated in ``A`` and ``C``), against PyDPF 1.2.3 (its ``LinearGaussian``
parts, ``ParticleFilter`` and ``MultinomialResampler``). Each side's ratio is to the hand-written
torch floor (``benchmarks/peers/lgssm_floor.py``) timed in its own process, in the same rounds:
the library's process runs the floor and the library, PyDPF's the floor and PyDPF. The library
runs its default step (the fused step, eager) with all outputs and with the log-evidence alone;
``--compile`` adds the fused step compiled, 10 steps a call.

Each peer runs in its own environment, as a long-lived worker (``benchmarks/peers/``), given by
the interpreter of that environment (``--particles-python``, ``--pydpf-python``; the workers'
docstrings give the two install commands). The library never imports either. One thread
everywhere; every implementation runs once in each round, in turn, and the figure is the median
over rounds (the first round warms up and compiles, untimed), so a busy machine slows all alike.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import torch
from adaptive_resampling import MU, PHI, SIGMA, Returns, StationaryPrior, Volatility, simulate
from floor_speed import N_PARTICLES, _floor, _library, _timed
from peers.lgssm_floor import FLOOR_ARGUMENTS
from peers.worker import Worker
from tensordict import TensorDict

from oldpf_td import build_filter, lgssm_params, simulate_lgssm

PEERS = Path(__file__).parent / "peers"
#: What ``particles`` records by default, as the library's outputs.
PARTICLES_RECORDS = ("log_evidence", "ess", "resampled")


def sv_floor(y: torch.Tensor, num_particles: int, seed: int) -> tuple[float, float, float]:
    """The stochastic-volatility bootstrap filter in plain torch: one stream, systematic
    resampling once the ESS falls below ``N / 2`` (decided on the host: a CPU loop), the
    log-evidence of each step kept. Returns ``(seconds, log-evidence, share resampled)``."""
    torch.manual_seed(seed)
    n, steps = num_particles, y.shape[1]
    log_two_pi = math.log(2 * math.pi)
    start = time.perf_counter()
    x = MU + SIGMA / math.sqrt(1 - PHI**2) * torch.randn(1, n, 1)
    log_weight = torch.full((1, n), -math.log(n))
    evidence = torch.empty(1, steps)
    resampled = 0
    for t in range(steps):
        x = MU + PHI * (x - MU) + SIGMA * torch.randn_like(x)
        log_likelihood = (-0.5 * (y[:, t].unsqueeze(1) ** 2 * torch.exp(-x) + x + log_two_pi)).squeeze(-1)
        unnormalised = log_weight + log_likelihood
        total = torch.logsumexp(unnormalised, -1, keepdim=True)
        evidence[:, t] = total.squeeze(-1)
        log_weight = unnormalised - total
        weight = log_weight.exp()
        if weight.square().sum().item() * 0.5 * n > 1.0:  # ESS = 1 / sum w^2 < N / 2
            cdf = weight.cumsum(-1)
            points = (torch.arange(n) + torch.rand(1, 1)) / n
            index = torch.searchsorted(cdf, points).clamp_(max=n - 1)
            x = x.gather(1, index.unsqueeze(-1))
            log_weight = torch.full((1, n), -math.log(n))
            resampled += 1
    return time.perf_counter() - start, evidence.sum().item(), resampled / steps


def sv_library(
    num_particles: int, outputs: tuple[str, ...] | None = None, compile_unroll: int = 0
) -> Callable[[TensorDict, int], tuple[float, float, float]]:
    """The library's bootstrap filter of the user-written model; ``compile_unroll > 0``: its fused
    step compiled, that many steps a call. The returned function times one pass."""
    pf = build_filter(
        dynamics=Volatility(),
        measurement=Returns(),
        prior=StationaryPrior(),
        num_particles=num_particles,
        resampler="systematic",
        outputs=outputs,
        compile_step=compile_unroll > 0,
        compile_unroll=max(compile_unroll, 1),
    )

    def run(stream: TensorDict, seed: int) -> tuple[float, float, float]:
        with torch.no_grad():
            start = time.perf_counter()
            result, _ = pf.filter(stream, generator=torch.Generator().manual_seed(seed))
            seconds = time.perf_counter() - start
        return seconds, result["log_evidence"].sum().item(), result["resampled"].float().mean().item()

    return run


def run_sv(args: argparse.Namespace) -> None:
    stream = simulate(1, args.steps)
    y = stream["observation"]
    folder = Path(tempfile.mkdtemp(prefix="peer_speed_"))
    observations = folder / "observations.json"
    observations.write_text(json.dumps(y[0, :, 0].tolist()))
    peer = Worker(
        args.particles_python,
        PEERS / "particles_sv.py",
        {"observations": str(observations), "mu": MU, "phi": PHI, "sigma": SIGMA},
    )
    print(
        f"threads 1; stochastic volatility, B = 1, T = {args.steps}, systematic, ESS < N/2, no gradient; "
        f"ms per step (median of {args.rounds} rounds); ratio to particles"
    )
    names = ["torch floor", "oldpf_td, all outputs", "oldpf_td, particles' records"]
    if args.compile:
        names.append("oldpf_td compiled, 10 steps a call")
    print("| N | particles | " + " | ".join(f"{name} | ratio" for name in names) + " |")
    print("| --- | --- |" + " --- | --- |" * len(names))
    checks, paired = [], []
    try:
        for n in args.particles:
            runs: dict[str, Callable[[int], tuple[float, float, float]]] = {
                "particles": lambda seed, n=n: _reply_figures(peer.request(particles=n, seed=seed)),
                "torch floor": lambda seed, n=n: sv_floor(y, n, seed),
            }
            library = {
                "oldpf_td, all outputs": sv_library(n),
                "oldpf_td, particles' records": sv_library(n, PARTICLES_RECORDS),
            }
            if args.compile:
                library["oldpf_td compiled, 10 steps a call"] = sv_library(n, compile_unroll=10)
            for name, run in library.items():
                runs[name] = lambda seed, run=run: run(stream, seed)
            figures = _rounds(runs, args.rounds)
            per_step = {
                name: 1e3 * statistics.median(f[0] for f in rows) / args.steps
                for name, rows in figures.items()
            }
            peer_ms = per_step["particles"]
            cells = " | ".join(f"{per_step[name]:.3f} | {per_step[name] / peer_ms:.2f}" for name in names)
            print(f"| {n:,} | {peer_ms:.3f} | {cells} |", flush=True)
            checks.append(
                f"N = {n:,}: " + "; ".join(f"{name} {_means(rows)}" for name, rows in figures.items())
            )
            paired.append(f"N = {n:,}: " + "; ".join(_paired(figures, name) for name in names))
    finally:
        peer.close()
    print("\nmean log-evidence over the rounds (share of steps resampled), a check that all filter alike:")
    for line in checks:
        print(f"  {line}")
    print("\npaired ratios to particles, one a round: median [95% interval of the median]:")
    for line in paired:
        print(f"  {line}")


def _paired(figures: dict[str, list[tuple]], name: str) -> str:
    """``name``'s time over ``particles``' time in the same round (:func:`_median_with_interval`)."""
    ratios = [f[0] / p[0] for f, p in zip(figures[name], figures["particles"], strict=True)]
    return f"{name} {_median_with_interval(ratios)}"


def _median_with_interval(ratios: list[float]) -> str:
    """The median of per-round ratios and the distribution-free 95% interval of that median (the
    order statistics of :func:`median_interval`)."""
    ordered = sorted(ratios)
    low, high = median_interval(len(ordered))
    return f"{statistics.median(ordered):.2f} [{ordered[low]:.2f}, {ordered[high]:.2f}]"


def median_interval(count: int, level: float = 0.95) -> tuple[int, int]:
    """The 0-based ranks ``(j, k)`` of the order statistics bracketing the median with at least
    ``level`` coverage for ``count`` independent draws (the binomial(count, 1/2) tails).

    >>> median_interval(21)
    (5, 15)
    """
    tail, low = 0.0, 0  # too few draws for the level: the whole range
    for rank in range(count // 2):
        tail += math.comb(count, rank) / 2**count  # P(fewer than rank + 1 draws below the median)
        if 2 * tail > 1 - level:
            break
        low = rank
    return low, count - 1 - low


def _means(rows: list[tuple]) -> str:
    """The mean log-evidence of ``rows`` and, in brackets, the mean share of steps resampled."""
    return f"{statistics.mean(f[1] for f in rows):.1f} ({statistics.mean(f[2] for f in rows):.1%})"


def _reply_figures(reply: dict) -> tuple[float, float, float]:
    return reply["seconds"], reply["log_evidence"], reply["resampled"]


def _rounds(runs: dict[str, Callable[[int], tuple]], rounds: int) -> dict[str, list[tuple]]:
    """Each run once a round, in turn, ``rounds + 1`` rounds (seeded by the round); the first
    round's results are dropped (warm-up)."""
    figures: dict[str, list[tuple]] = {name: [] for name in runs}
    for round_index in range(rounds + 1):
        for name, run in runs.items():
            result = run(round_index)
            if round_index:
                figures[name].append(result)
    return figures


def run_lgssm(args: argparse.Namespace) -> None:
    params = lgssm_params(5)
    observations = {
        batch: simulate_lgssm(params, batch, args.steps, generator=torch.Generator().manual_seed(0))[
            "observation"
        ]
        for batch in args.streams
    }
    folder = Path(tempfile.mkdtemp(prefix="peer_speed_"))
    model = {key: getattr(params, key) for key in FLOOR_ARGUMENTS}
    model["observations"] = {str(batch): y for batch, y in observations.items()}
    torch.save(model, folder / "model.pt")
    peer = Worker(
        args.pydpf_python,
        PEERS / "pydpf_lgssm.py",
        {"model": str(folder / "model.pt"), "particles": N_PARTICLES},
    )
    library = {
        "floor": _floor(params, N_PARTICLES),
        "oldpf_td, all outputs": _library(params, N_PARTICLES),
        "oldpf_td, log-evidence only": _library(params, N_PARTICLES, outputs=("log_evidence",)),
    }
    if args.compile:
        library["oldpf_td compiled, 10 steps a call"] = _library(
            params, N_PARTICLES, compile_step=True, compile_unroll=10
        )
    names = [name for name in library if name != "floor"]
    print(
        f"threads 1; d = 5, N = {N_PARTICLES}, T = {args.steps}, multinomial every step, float32; "
        f"ms per step (median of {args.rounds} rounds); each ratio to the floor of its own process"
    )
    print(
        "| B | pass | floor | "
        + " | ".join(f"{name} | ratio" for name in names)
        + " | floor (PyDPF's process) | PyDPF | ratio |"
    )
    print("| --- | --- | --- |" + " --- | --- |" * len(names) + " --- | --- | --- |")
    paired = []
    try:
        for batch, y in observations.items():
            for backward in (False, True):
                runs: dict[str, Callable[[int], tuple]] = {
                    name: lambda seed, run=run, parameters=parameters, backward=backward, y=y: (
                        _timed(run, parameters, y, backward),
                    )
                    for name, (run, parameters) in library.items()
                }
                for implementation in ("floor", "pydpf"):
                    runs[f"peer {implementation}"] = (
                        lambda seed, implementation=implementation, batch=batch, backward=backward: (
                            peer.request(
                                implementation=implementation, streams=batch, backward=backward, seed=seed
                            )["seconds"],
                        )
                    )
                figures = _rounds(runs, args.rounds)
                ms = {name: 1e3 * statistics.median(f[0] for f in rows) for name, rows in figures.items()}
                cells = " | ".join(f"{ms[name]:.3f} | {ms[name] / ms['floor']:.2f}" for name in names)
                peer_floor, pydpf = ms["peer floor"], ms["peer pydpf"]
                kind = "fwd+bwd" if backward else "fwd"
                print(
                    f"| {batch} | {kind} | {ms['floor']:.3f} | {cells} | {peer_floor:.3f} | {pydpf:.3f} | "
                    f"{pydpf / peer_floor:.2f} |",
                    flush=True,
                )
                cell = "; ".join(_paired_to_pydpf(figures, name) for name in names)
                paired.append(f"B = {batch} {kind}: {cell}")
    finally:
        peer.close()
    print("\neach round's ratio to its floor over PyDPF's in the same round: median [95% interval]:")
    for line in paired:
        print(f"  {line}")


def _paired_to_pydpf(figures: dict[str, list[tuple]], name: str) -> str:
    """Per round, ``name``'s ratio to the floor of its process over PyDPF's to the floor of its own
    (:func:`_median_with_interval`): below 1, ``name`` is the nearer to its floor."""
    rows = zip(figures[name], figures["floor"], figures["peer pydpf"], figures["peer floor"], strict=True)
    ratios = [(own[0] / floor[0]) / (pydpf[0] / peer_floor[0]) for own, floor, pydpf, peer_floor in rows]
    return f"{name} {_median_with_interval(ratios)}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="model", required=True)
    sv = commands.add_parser("sv", help="stochastic volatility against particles 0.4")
    sv.add_argument(
        "--particles-python", required=True, help="the interpreter of an environment with particles"
    )
    sv.add_argument("--particles", type=int, nargs="+", default=[1000, 10000])
    sv.add_argument("--steps", type=int, default=750)
    lgssm = commands.add_parser("lgssm", help="the 5-d linear Gaussian model against PyDPF 1.2.3")
    lgssm.add_argument("--pydpf-python", required=True, help="the interpreter of an environment with pydpf")
    lgssm.add_argument("--streams", type=int, nargs="+", default=[1, 64])
    lgssm.add_argument("--steps", type=int, default=200)
    for command in (sv, lgssm):
        command.add_argument("--rounds", type=int, default=7)
        command.add_argument(
            "--compile", action="store_true", help="also the fused step compiled, 10 steps a call"
        )
    args = parser.parse_args()
    torch.set_num_threads(1)
    {"sv": run_sv, "lgssm": run_lgssm}[args.model](args)


if __name__ == "__main__":
    main()
