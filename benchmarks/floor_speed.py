"""The library's bootstrap filter against a hand-written torch floor, timed in the same rounds.

    python benchmarks/floor_speed.py [--threads 1] [--streams 1 64] [--steps 200] [--rounds 5]
                                      [--compile [--unroll 10]]

The linear Gaussian model of the paper at d = 5 (``lgssm_params(5)``), N = 100 particles,
multinomial resampling at every step, float32. The floor is the same filter written directly
in torch: propagate, weigh by the Gaussian likelihood (whitened by a precomputed inverse
factor), estimate, resample, with no module, TensorDict or check in between. Both run the same
steps; forward (no gradient) and forward+backward (the log-evidence differentiated with respect
to ``A`` and ``C``). The library runs its fused step (``ParticleFilter``'s ``fused``, the default
where the step allows it) and, in the same rounds, the generic step (``fused=False``), each
recording all the per-step outputs and the log-evidence alone; ``--compile`` adds the generic
step through ``torch.compile`` and the fused step compiled (``compile_step=True``), and
``--unroll K`` the fused step compiled with ``K`` steps a compiled call (``compile_unroll=K``). The
implementations alternate within each round and the figure is the median over rounds, so a busy
machine slows all alike; the ratio is the one to read. The first round warms up (and compiles)
untimed; its seconds are printed below the table.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import torch
from peers.lgssm_floor import lgssm_floor
from tensordict import TensorDict

from oldpf_td import build_filter, known_linear_gaussian, lgssm_params, simulate_lgssm

N_PARTICLES = 100
DIM = 5


def _floor(params, num_particles: int) -> tuple[Callable[[torch.Tensor], torch.Tensor], list[torch.Tensor]]:
    """The plain torch bootstrap filter (:func:`peers.lgssm_floor.lgssm_floor`) of ``params``."""
    return lgssm_floor(
        params.transition,
        params.emission,
        params.transition_cov,
        params.emission_cov,
        params.initial_mean,
        params.initial_cov,
        num_particles,
    )


def _library(
    params,
    num_particles: int,
    outputs: tuple[str, ...] | None = None,
    compiled: bool = False,
    fused: bool = True,
    compile_step: bool = False,
    compile_unroll: int = 1,
) -> tuple[Callable[[torch.Tensor], torch.Tensor], list[torch.Tensor]]:
    """The library's bootstrap filter; ``outputs``: the per-step outputs it records (all by
    default); ``compiled``: its step through ``torch.compile`` (compiled in the warm-up round;
    the generic step); ``fused``: the fused step (``ParticleFilter``'s ``fused``), else the
    generic one (a ``TensorDictSequential`` over TensorDicts); ``compile_step``: the fused step
    through ``torch.compile`` (``ParticleFilter``'s ``compile_step``), ``compile_unroll`` steps a
    compiled call."""
    dynamics, measurement, prior = known_linear_gaussian(params)
    pf = build_filter(
        dynamics=dynamics,
        measurement=measurement,
        prior=prior,
        num_particles=num_particles,
        resampler="multinomial",
        ess_threshold=1.0,  # every step: the committed figures' setting
        outputs=outputs,
        fused=fused and not compiled,
        compile_step=compile_step,
        compile_unroll=compile_unroll,
    )
    if compiled:
        pf.step = torch.compile(pf.step)
    weights = [dynamics.mean_map.layer.weight, measurement.mean_map.layer.weight]
    for weight in weights:
        weight.requires_grad_(True)

    def run(y: torch.Tensor) -> torch.Tensor:
        outputs, _ = pf.filter(TensorDict({"observation": y}, batch_size=y.shape[:2]))
        return outputs["log_evidence"].sum(1)

    return run, weights


def _timed(
    run: Callable[[torch.Tensor], torch.Tensor], parameters: list[torch.Tensor], y, backward: bool
) -> float:
    start = time.perf_counter()
    if backward:
        evidence = run(y)
        grads = torch.autograd.grad(evidence.sum(), parameters)
        assert all(torch.isfinite(g).all() for g in grads)
    else:
        with torch.no_grad():
            run(y)
    return (time.perf_counter() - start) / y.shape[1]


def print_table(
    implementations: dict[str, tuple[Callable[[torch.Tensor], torch.Tensor], list[torch.Tensor]]],
    params,
    streams: list[int],
    steps: int,
    rounds: int,
) -> None:
    """Time ``implementations`` (name: ``(run, parameters)``, one named ``floor``) alternately in
    each round on LGSSM observations from ``params``, forward and forward+backward, at each number
    of streams; print the Markdown table of the medians over rounds (ms per step) and the ratios."""
    library = [name for name in implementations if name != "floor"]
    first_rounds: list[str] = []
    print("| B | pass | floor | " + " | ".join(f"{name} | ratio" for name in library) + " |")
    print("| --- | --- | --- |" + " --- | --- |" * len(library))
    for batch in streams:
        y = simulate_lgssm(params, batch, steps, generator=torch.Generator().manual_seed(0))["observation"]
        for backward in (False, True):
            times: dict[str, list[float]] = {name: [] for name in implementations}
            for _ in range(rounds + 1):  # the first round warms up
                for name, (run, parameters) in implementations.items():
                    times[name].append(_timed(run, parameters, y, backward))
            medians = {name: statistics.median(times[name][1:]) * 1e3 for name in implementations}
            floor = medians["floor"]
            cells = " | ".join(f"{medians[name]:.3f} | {medians[name] / floor:.2f}" for name in library)
            kind = "fwd+bwd" if backward else "fwd"
            print(f"| {batch} | {kind} | {floor:.3f} | {cells} |", flush=True)
            first_rounds.append(
                f"B = {batch} {kind}: "
                + ", ".join(f"{name} {times[name][0] * steps:.1f}" for name in implementations)
            )
    print("\nseconds of the untimed first round (warm-up, compiling):")
    for line in first_rounds:
        print(f"  {line}")


def add_unroll_argument(parser: argparse.ArgumentParser) -> None:
    """``--unroll K ...``: also the compiled fused step with ``K`` steps a compiled call."""
    parser.add_argument(
        "--unroll",
        type=int,
        nargs="*",
        default=[],
        help="with --compile, also the compiled fused step with this many steps a compiled call",
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--streams", type=int, nargs="+", default=[1, 64])
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument(
        "--compile",
        action="store_true",
        help="also time the generic and the fused step through torch.compile",
    )
    add_unroll_argument(parser)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    params = lgssm_params(DIM)
    print(f"threads {args.threads}; d = {DIM}, N = {N_PARTICLES}, T = {args.steps}, float32; ms per step")
    evidence = ("log_evidence",)
    implementations = {
        "floor": _floor(params, N_PARTICLES),
        "generic step": _library(params, N_PARTICLES, fused=False),
        "fused step": _library(params, N_PARTICLES),
        "generic, log-evidence only": _library(params, N_PARTICLES, outputs=evidence, fused=False),
        "fused, log-evidence only": _library(params, N_PARTICLES, outputs=evidence),
    }
    if args.compile:
        implementations["compiled generic step"] = _library(params, N_PARTICLES, compiled=True)
        implementations["fused, compiled"] = _library(params, N_PARTICLES, compile_step=True)
        for unroll in args.unroll:
            implementations[f"fused, compiled, {unroll} steps a call"] = _library(
                params, N_PARTICLES, compile_step=True, compile_unroll=unroll
            )
    print_table(implementations, params, args.streams, args.steps, args.rounds)


if __name__ == "__main__":
    main()
