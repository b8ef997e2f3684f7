"""The resamplers side by side on a linear Gaussian model, against the Kalman filter.

Run from the repository root (a few minutes on one thread)::

    OMP_NUM_THREADS=1 .venv/bin/python studies/resamplers.py [--seeds 10] [--streams 8] [--steps 50]

The model: d = 2, ``A = [[0.9, 0.05], [0.05, 0.9]]``, ``Q = 0.1 I``, ``C = I``, ``R = I``,
``x_0 ~ N(0, I)``: a persistent state, where resampling errors accumulate. For each seed a
fresh set of streams is simulated and filtered by the bootstrap filter (N = 100, resampling
every step, float64) with each resampler: multinomial, systematic, soft (systematic, ``alpha =
0.5``) and ``ot`` at ``epsilon = 0.3`` and ``1`` (``std`` scaling, tolerance 1e-3, at most 1,000
iterations). Per resampler, over the seeds (mean and standard error of the per-seed figures):

- RMSE of the filtering mean to the true state, and to the Kalman mean;
- the log-likelihood error per step against the Kalman filter's (its bias);
- the cosine between the gradient of the log-likelihood estimate in the transition matrix
  ``A`` (autograd through the filter, the ``values`` estimator) and the Kalman filter's exact one;
- the time per filter step with the backward pass (all the streams of a seed at once).

It prints a markdown table (the one in ``docs/results/report.md``).
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
import warnings

import torch
from tensordict import TensorDict

from oldpf_td.data.kalman import kalman_filter
from oldpf_td.data.lgssm import simulate_lgssm
from oldpf_td.modules.filter import build_filter
from oldpf_td.modules.linear_gaussian import LGSSMParams, known_linear_gaussian
from oldpf_td.modules.resampling import Resampler

F64 = torch.float64
PARTICLES = 100
EVERY_STEP = 1.0  # the ESS threshold: resample at every step
RESAMPLERS = {
    "multinomial": lambda: Resampler("multinomial", EVERY_STEP),
    "systematic": lambda: Resampler("systematic", EVERY_STEP),
    "soft (systematic, alpha 0.5)": lambda: Resampler("systematic", EVERY_STEP, soft_alpha=0.5),
    "ot, epsilon 0.3": lambda: Resampler("ot", EVERY_STEP, epsilon=0.3, max_iterations=1000),
    "ot, epsilon 1": lambda: Resampler("ot", EVERY_STEP, epsilon=1.0, max_iterations=1000),
}


def model(transition: torch.Tensor | None = None) -> LGSSMParams:
    """The study's model (its transition matrix replaced by ``transition`` if given)."""
    eye = torch.eye(2, dtype=F64)
    a = torch.tensor([[0.9, 0.05], [0.05, 0.9]], dtype=F64) if transition is None else transition
    return LGSSMParams(
        transition=a,
        transition_cov=0.1 * eye,
        emission=eye.clone(),
        emission_cov=eye.clone(),
        initial_mean=torch.zeros(2, dtype=F64),
        initial_cov=eye.clone(),
    )


def exact_gradient(observation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The Kalman filter's log-likelihood ``(B,)`` and its gradient in ``A``, summed over streams."""
    a = model().transition.clone().requires_grad_()
    result = kalman_filter(model(a), observation)
    (grad,) = torch.autograd.grad(result.log_likelihood.sum(), a)
    return result, grad


def filter_run(resampler: Resampler, observation: torch.Tensor, seed: int) -> dict[str, torch.Tensor | float]:
    """The bootstrap filter's outputs, its gradient in ``A`` and the time per step."""
    dynamics, measurement, prior = known_linear_gaussian(model())
    pf = build_filter(
        dynamics=dynamics, measurement=measurement, prior=prior, num_particles=PARTICLES, resampler=resampler
    )
    transition = dynamics.mean_map.layer.weight  # x_t = A x_{t-1} + noise: the weight is A
    transition.requires_grad_(True)
    batch, steps = observation.shape[:2]
    torch.manual_seed(seed)
    start = time.perf_counter()
    outputs, _ = pf.filter(TensorDict({"observation": observation}, [batch, steps]))
    (grad,) = torch.autograd.grad(outputs["log_evidence"].sum(), transition)
    seconds = time.perf_counter() - start
    return {"outputs": outputs, "grad": grad, "step_ms": 1e3 * seconds / steps}


def seed_figures(seed: int, streams: int, steps: int) -> dict[str, dict[str, float]]:
    """Each resampler's figures on the streams of one seed."""
    generator = torch.Generator().manual_seed(seed)
    data = simulate_lgssm(model(), batch_size=streams, num_steps=steps, generator=generator)
    observation, state = data["observation"], data["state"]
    kalman, exact = exact_gradient(observation)
    figures = {}
    for name, make in RESAMPLERS.items():
        run = filter_run(make(), observation, 1000 + seed)
        outputs = run["outputs"]
        estimate = outputs["estimate"].detach()
        grad = run["grad"].flatten()
        error = outputs["log_evidence"].detach().sum(-1) - kalman.log_likelihood
        figures[name] = {
            "rmse": (estimate - state).square().mean().sqrt().item(),
            "rmse_kalman": (estimate - kalman.means).square().mean().sqrt().item(),
            "bias": (error.mean() / steps).item(),
            "cosine": torch.nn.functional.cosine_similarity(grad, exact.flatten(), 0).item(),
            "step_ms": run["step_ms"],
        }
    return figures


def summary(values: list[float], digits: int) -> str:
    """``mean (standard error)`` over the seeds."""
    mean = statistics.fmean(values)
    error = statistics.stdev(values) / math.sqrt(len(values)) if len(values) > 1 else float("nan")
    return f"{mean:.{digits}f} ({error:.{digits}f})"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--streams", type=int, default=8, help="streams a seed")
    parser.add_argument("--steps", type=int, default=50)
    args = parser.parse_args()
    warnings.simplefilter("error", RuntimeWarning)  # an unconverged Sinkhorn row fails the study
    per_seed = [seed_figures(seed, args.streams, args.steps) for seed in range(args.seeds)]
    print(
        f"{args.seeds} seeds x {args.streams} streams x {args.steps} steps, N = {PARTICLES}, "
        f"torch {torch.__version__}, {torch.get_num_threads()} thread(s); mean (standard error) over seeds"
    )
    print(
        "| resampler | RMSE to the state | RMSE to the Kalman mean | log-likelihood error a step "
        "| gradient cosine with the exact | ms a step (forward + backward) |"
    )
    print("| --- | --- | --- | --- | --- | --- |")
    for name in RESAMPLERS:
        column = {key: [seed[name][key] for seed in per_seed] for key in per_seed[0][name]}
        cells = [
            summary(column["rmse"], 4),
            summary(column["rmse_kalman"], 4),
            summary(column["bias"], 4),
            summary(column["cosine"], 3),
            summary(column["step_ms"], 1),
        ]
        print(f"| {name} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
