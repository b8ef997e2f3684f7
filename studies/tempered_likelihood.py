"""Why an ELBO of bootstrap particles prefers a wider observation noise (linear Gaussian model).

    python studies/tempered_likelihood.py
    python studies/tempered_likelihood.py --d 2 5 --particles 100 1000 10000 --factors 1 2 4 8 16 32

The online model of the ``paper`` variant (``y = 10 x + N(0, 0.1 I)``, unit process noise) is
filtered with its true dynamics and its observation noise's standard deviation multiplied by a
factor ``k`` (``k = 1``: the true model). For each dimension, particle count and factor it prints,
per step and averaged over streams and steps:

- ``estimate``: the filter's mean log-evidence increment ``log mean_i w_t^i``, the quantity whose
  window sums the online ELBO averages (here with nothing learned);
- ``exact``: the same model's exact log-likelihood increment (Kalman), highest at ``k = 1``;
- the filter's RMSE against the true states, and its mean effective sample size.

``estimate`` is, in expectation, below ``exact``, by more the more the weights vary. A bootstrap
filter's weights under the true model's narrow likelihood are degenerate at ``N = 100``, so the
factor that maximises ``estimate`` can lie above 1: the objective itself prefers a tempered
likelihood, whatever the optimiser does. ``--proposal optimal`` draws from the locally optimal
proposal instead, whose weights do not depend on the particle drawn (its estimate is exact for
every ``N``).
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import torch
from tensordict import TensorDict

from oldpf_td.data.kalman import kalman_filter
from oldpf_td.data.lgssm import lgssm_params, simulate_lgssm
from oldpf_td.modules.filter import build_filter
from oldpf_td.modules.learned_linear_gaussian import LinearGaussianProposal, learned_linear_gaussian
from oldpf_td.modules.linear_gaussian import LGSSMParams
from oldpf_td.modules.priors import GaussianPrior


def tempered(params: LGSSMParams, factor: float) -> LGSSMParams:
    """``params`` with the observation noise's standard deviation multiplied by ``factor``."""
    return dataclasses.replace(params, emission_cov=params.emission_cov * factor**2)


def filter_statistics(
    params: LGSSMParams, data: TensorDict, num_particles: int, proposal: str
) -> dict[str, float]:
    """Mean log-evidence estimate per step, RMSE and mean ESS of one filter of ``params``."""
    dynamics, measurement = learned_linear_gaussian(params, noise_parameterisation="bounded")
    pf = build_filter(
        dynamics=dynamics,
        measurement=measurement,
        prior=GaussianPrior(params.initial_mean, params.initial_cov),
        num_particles=num_particles,
        proposal=LinearGaussianProposal(dynamics, measurement) if proposal == "optimal" else None,
        ess_threshold=1.0,  # every step: the committed figures' setting
    )
    with torch.no_grad():
        outputs, _ = pf.filter(TensorDict({"observation": data["observation"]}, data.batch_size))
    error = (outputs["estimate"] - data["state"]).square().sum(-1).sqrt()
    return {
        "estimate": outputs["log_evidence"].mean().item(),
        "rmse": error.mean().item(),
        "ess": outputs["ess"].mean().item(),
    }


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--d", type=int, nargs="+", default=[2, 5])
    parser.add_argument("--particles", type=int, nargs="+", default=[100, 1000, 10000])
    parser.add_argument("--factors", type=float, nargs="+", default=[1.0, 2.0, 4.0, 8.0, 16.0, 32.0])
    parser.add_argument("--streams", type=int, default=20)
    parser.add_argument("--steps", type=int, default=500)
    parser.add_argument("--proposal", choices=["bootstrap", "optimal"], default="bootstrap")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(
        f"torch {torch.__version__}, {args.threads} thread(s); paper online LGSSM, {args.streams} streams x "
        f"{args.steps} steps, {args.proposal} proposal; per step, means over streams and steps"
    )
    print(
        f"{'d':>3} {'N':>6} {'k':>6} | {'estimate':>9} {'exact':>9} {'gap':>7} | {'RMSE':>6} {'ESS':>7} | s"
    )
    for d in args.d:
        truth = lgssm_params(d, stage="online", variant="paper", dtype=torch.float64)
        data = simulate_lgssm(
            truth, args.streams, args.steps, generator=torch.Generator().manual_seed(args.seed)
        )
        for num_particles in args.particles:
            for factor in args.factors:
                start = time.perf_counter()
                model = tempered(truth, factor)
                exact = kalman_filter(model, data["observation"]).log_likelihood_increments.mean().item()
                torch.manual_seed(args.seed)
                stats = filter_statistics(model, data, num_particles, args.proposal)
                print(
                    f"{d:>3} {num_particles:>6} {factor:>6g} | {stats['estimate']:>9.2f} {exact:>9.2f} "
                    f"{exact - stats['estimate']:>7.2f} | {stats['rmse']:>6.3f} {stats['ess']:>7.1f} | "
                    f"{time.perf_counter() - start:.0f}"
                )


if __name__ == "__main__":
    main()
