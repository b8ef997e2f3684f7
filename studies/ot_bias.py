"""The OT resampler's log-likelihood bias against the Kalman filter, as a function of epsilon.

Run from the repository root::

    OMP_NUM_THREADS=1 .venv/bin/python studies/ot_bias.py [--epsilons 3 1 0.3 0.1] [--model persistent]

The bootstrap filter (N = 100, resampling every step, float64) with systematic, multinomial and
``ot`` resampling (``std`` scaling, tolerance 1e-3, at most 1,000 iterations) at each epsilon, on
64 streams of 50 steps (simulation seed 0, filter seed 1) of ``--model``: ``persistent`` (the 1-D
model ``A = 0.9, Q = 0.1, C = R = 1, x_0 ~ N(0, 1)``, where resampling errors accumulate) or
``paper`` (``lgssm_params(2, "pretrain", "paper")``). Per resampler it prints the mean per-step
error of the log-likelihood estimate against the Kalman filter's, with its standard error over
the streams, and the RMSE of the filtering mean to the Kalman mean. The table in
``docs/resampling.md`` (the default model); ``tests/test_ot.py`` checks its fit.
"""

from __future__ import annotations

import argparse
import warnings

import torch
from tensordict import TensorDict

from oldpf_td.data.kalman import kalman_filter
from oldpf_td.data.lgssm import lgssm_params, simulate_lgssm
from oldpf_td.modules.filter import build_filter
from oldpf_td.modules.linear_gaussian import LGSSMParams, known_linear_gaussian
from oldpf_td.modules.resampling import Resampler

F64 = torch.float64
STREAMS, STEPS, PARTICLES = 64, 50, 100
EVERY_STEP = 1.0  # the ESS threshold: resample at every step


def persistent_model() -> LGSSMParams:
    """The 1-D model of the documented bias."""

    def one(value: float) -> torch.Tensor:
        return torch.tensor([[value]], dtype=F64)

    return LGSSMParams(
        transition=one(0.9),
        transition_cov=one(0.1),
        emission=one(1.0),
        emission_cov=one(1.0),
        initial_mean=torch.zeros(1, dtype=F64),
        initial_cov=one(1.0),
    )


def row(name: str, resampler: Resampler, params: LGSSMParams, observation: torch.Tensor, kalman) -> str:
    """One resampler's table row."""
    dynamics, measurement, prior = known_linear_gaussian(params)
    pf = build_filter(
        dynamics=dynamics, measurement=measurement, prior=prior, num_particles=PARTICLES, resampler=resampler
    )
    torch.manual_seed(1)
    with torch.no_grad():
        outputs, _ = pf.filter(TensorDict({"observation": observation}, list(observation.shape[:2])))
    error = (outputs["log_evidence"].sum(-1) - kalman.log_likelihood) / STEPS
    rmse = (outputs["estimate"] - kalman.means).square().mean().sqrt().item()
    standard_error = error.std().item() / STREAMS**0.5
    return f"| {name} | {error.mean().item():.4f} ({standard_error:.4f}) | {rmse:.3f} |"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--epsilons", type=float, nargs="+", default=[0.1, 0.3, 1.0, 3.0])
    parser.add_argument("--model", choices=["persistent", "paper"], default="persistent")
    args = parser.parse_args()
    warnings.simplefilter("ignore", RuntimeWarning)  # a capped Sinkhorn row: run as it is
    params = persistent_model() if args.model == "persistent" else lgssm_params(2, "pretrain", "paper", F64)
    generator = torch.Generator().manual_seed(0)
    data = simulate_lgssm(params, batch_size=STREAMS, num_steps=STEPS, generator=generator)
    observation = data["observation"]
    kalman = kalman_filter(params, observation)
    print("| resampler | per-step log-likelihood error (standard error) | RMSE to the Kalman mean |")
    print("| --- | --- | --- |")
    for name in ("systematic", "multinomial"):
        print(row(name, Resampler(name, EVERY_STEP), params, observation, kalman), flush=True)
    for epsilon in args.epsilons:
        resampler = Resampler("ot", EVERY_STEP, epsilon=epsilon, max_iterations=1000)
        print(row(f"ot, epsilon {epsilon:g}", resampler, params, observation, kalman), flush=True)


if __name__ == "__main__":
    main()
