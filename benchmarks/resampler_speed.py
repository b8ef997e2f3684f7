"""Time per filter step of the bootstrap LGSSM filter with each resampler (figures, not a test).

Run from the repository root::

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/resampler_speed.py [--particles 100 1000] [--batch 1]

It builds the bootstrap filter of the known linear Gaussian model (``lgssm_params(d, "pretrain",
"paper")``, float32, ``d = 2``) with each resampler: the four index-based schemes, soft resampling
(systematic, ``alpha = 0.5``) and ``ot`` (``epsilon = 0.5``, the default, and ``0.1``; tolerance
1e-3, at most 100 iterations, ``std`` scaling: the defaults), resampling at every step. For each
``N`` it prints the time per step of a 10-step window without autograd and with the backward pass
of the summed log-evidence (a 2-step window at ``N > 100``, for memory; autograd through the
Sinkhorn iterations, or with ``implicit`` the implicit gradient). ``--only ot`` times the ``ot``
rows alone (``--only multinomial systematic stratified residual`` the others). Each figure is
the best, over ``--repeats`` repeats, of the median of ``--inner`` timed
windows (``time.perf_counter``; a fifth as many at ``N > 100``) after a warm-up. The
index-based schemes run the fused step (the default), ``ot`` the generic one (it has no fused
form).
"""

from __future__ import annotations

import argparse
import warnings
from collections.abc import Callable

import torch
from step_speed import best_median
from tensordict import TensorDict

from oldpf_td.data.lgssm import lgssm_params, simulate_lgssm
from oldpf_td.modules.filter import build_filter
from oldpf_td.modules.linear_gaussian import known_linear_gaussian
from oldpf_td.modules.resampling import Resampler

WINDOW = 10
EVERY_STEP = 1.0  # the ESS threshold: resample at every step
#: The window with the backward pass at N > 100: autograd through ``ot``'s iterations keeps
#: two ``(B, N, N)`` tensors an iteration (about 0.8 GB a step at N = 1,000, float32).
SHORT_WINDOW = 2
RESAMPLERS: dict[str, Callable[[], Resampler]] = {
    "multinomial": lambda: Resampler("multinomial", EVERY_STEP),
    "systematic": lambda: Resampler("systematic", EVERY_STEP),
    "stratified": lambda: Resampler("stratified", EVERY_STEP),
    "residual": lambda: Resampler("residual", EVERY_STEP),
    "soft (systematic, alpha 0.5)": lambda: Resampler("systematic", EVERY_STEP, soft_alpha=0.5),
    "ot, epsilon 0.1": lambda: Resampler("ot", EVERY_STEP, epsilon=0.1),
    "ot, epsilon 0.1, implicit": lambda: Resampler("ot", EVERY_STEP, epsilon=0.1, ot_gradient="implicit"),
    "ot, epsilon 0.5": lambda: Resampler("ot", EVERY_STEP, epsilon=0.5),
}


def window_fn(
    resampler: Resampler, particles: int, batch: int, grad: bool, steps: int
) -> Callable[[], object]:
    """One 10-step window of the bootstrap filter, without autograd or with the backward pass of
    its log-evidence to the models' parameters (the dynamics' and measurement's linear maps)."""
    params = lgssm_params(2, "pretrain", "paper")
    dynamics, measurement, prior = known_linear_gaussian(params)
    pf = build_filter(
        dynamics=dynamics, measurement=measurement, prior=prior, num_particles=particles, resampler=resampler
    )
    for parameter in pf.parameters():  # the known model's maps are frozen: learn them here
        parameter.requires_grad_(grad)
    y = simulate_lgssm(params, batch_size=batch, num_steps=steps, generator=torch.Generator().manual_seed(0))
    window = TensorDict({"observation": y["observation"]}, [batch, steps])

    def run() -> object:
        if not grad:
            with torch.no_grad():
                return pf.filter(window)
        outputs, _ = pf.filter(window)
        outputs["log_evidence"].sum().backward()
        return None

    return run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--particles", type=int, nargs="+", default=[100, 1000], help="N values")
    parser.add_argument("--batch", type=int, default=1, help="B, streams")
    parser.add_argument("--repeats", type=int, default=3, help="repeats; the best median is kept")
    parser.add_argument("--inner", type=int, default=5, help="timed windows per repeat")
    parser.add_argument(
        "--only", nargs="*", default=[""], help="time only the rows whose name contains one of these"
    )
    args = parser.parse_args()
    torch.manual_seed(0)
    warnings.simplefilter("ignore", RuntimeWarning)  # unconverged Sinkhorn rows: timed as they are
    print(f"torch {torch.__version__}, {torch.get_num_threads()} thread(s), B = {args.batch}, ms per step")
    print(
        "| resampler | "
        + " | ".join(f"N = {n:,} no grad | N = {n:,} with backward" for n in args.particles)
        + " |"
    )
    print("| --- |" + " --- |" * (2 * len(args.particles)))
    for name, make in RESAMPLERS.items():
        if not any(part in name for part in args.only):
            continue
        cells = []
        for n in args.particles:
            for grad in (False, True):
                inner = args.inner if n <= 100 else max(1, args.inner // 5)
                steps = SHORT_WINDOW if grad and n > 100 else WINDOW
                seconds = best_median(window_fn(make(), n, args.batch, grad, steps), args.repeats, inner, 1)
                cells.append(f"{1e3 * seconds / steps:.2f}")
        print(f"| {name} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
