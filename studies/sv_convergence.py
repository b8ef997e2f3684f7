"""Online maximum likelihood on a nonlinear, non-Gaussian model: stochastic volatility.

    OMP_NUM_THREADS=1 python studies/sv_convergence.py --seeds 0 1 2 3 4 5 6 7 8 9 --steps 10000 \\
        --out docs/results/data/sv_convergence

The model (1-d state, three parameters ``theta = (mu, phi, sigma)``; ``y`` a return, ``x`` its
log-variance)::

    x_0 ~ N(-1, 1),   x_t = mu + phi (x_{t-1} - mu) + sigma e_t,   y_t = exp(x_t / 2) v_t,

``e_t, v_t ~ N(0, 1)``, the truth ``(-1, 0.95, 0.3)``: the observation density is not Gaussian
in ``x`` and the state's memory (``phi = 0.95``: 0.6 after 10 steps) is long against a window
of 10. Seed ``k`` simulates one stream (``torch.Generator().manual_seed(k)``).

The reference is the offline maximum-likelihood estimate on each stream, from the exact
likelihood of a grid filter (``volatility_log_likelihood``, a point-mass filter: the filtering
density on ``--grid`` points of ``[-8, 5]``, the transition integrated by the trapezoid rule,
float64; its error against a grid four times finer is printed, and is far below the Monte Carlo
errors here), maximised by LBFGS
from the truth; its statistical standard errors come from the Hessian of the log-likelihood
(central differences of the gradient).

Online: ``OnlineLearner`` on each stream with ``--draws`` independent filters (members of one
ensemble: ``seeds x draws`` members, one stream each), a bootstrap filter of ``--particles``
particles per member resampling every step, windows of ``--window`` with the particles carried,
Adam at ``lr (1 + k / k0) ** -0.6`` (``k`` the window), the Polyak average of the second half
of the iterates as the estimate. ``mu``, ``atanh(phi)`` and ``log(sigma)`` learn, from the two
``--starts``. The Monte Carlo standard error of a stream's online estimate is the spread of its
draws over ``sqrt(draws)`` (the standard error of their mean): the criterion of issue 36 is that
the mean of the draws is within two of these of the MLE, parameter by parameter, on every seed.
The table also gives the distance in units of the MLE's statistical standard error (how much
the difference matters for the estimate) and the exact (grid) log-likelihood gap per step.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import torch
from tensordict import TensorDict

from oldpf_td.modules.filter import build_filter
from oldpf_td.modules.priors import GaussianPrior
from oldpf_td.modules.volatility import (
    VolatilityDynamics,
    VolatilityReturns,
    simulate_volatility,
    theta_to_unconstrained,
    unconstrained_to_theta,
    volatility_log_likelihood,
)
from oldpf_td.online import LearningOptions, OnlineLearner, Recording
from oldpf_td.optim import decreasing_step, make_optimizer

F64 = torch.float64
LOG_2PI = math.log(2 * math.pi)
NAMES = ("mu", "phi", "sigma")
TRUTH = (-1.0, 0.95, 0.3)
PRIOR_MEAN, PRIOR_VARIANCE = -1.0, 1.0
#: The starts: one below the truth in every parameter, one above in ``phi`` and below in ``sigma``
#: (and the truth itself, near the MLE: where an estimator's own fixed point shows).
STARTS = {"low": (-0.5, 0.85, 0.5), "high": (-1.5, 0.98, 0.15), "truth": TRUTH}
ESTIMATORS = ("values", "stop_gradient", "paris", "recursive", "marginal")
#: The grid of the exact likelihood (in log-variance): the filtering densities of the truth and
#: of the estimates live well inside it.
GRID_BOUNDS = (-8.0, 5.0)


# ---------------------------------------------------------------------------- the exact likelihood


def unconstrained(theta: tuple[float, float, float]) -> torch.Tensor:
    """``(mu, atanh(phi), log(sigma))``: the learned coordinates, float64."""
    return theta_to_unconstrained(torch.tensor(theta, dtype=F64))


def simulate(theta: tuple[float, float, float], steps: int, seed: int) -> torch.Tensor:
    """Seed ``seed``'s stream ``(steps,)`` of returns, float64, from the study's prior."""
    generator = torch.Generator().manual_seed(seed)
    return simulate_volatility(theta, steps, PRIOR_MEAN, PRIOR_VARIANCE, generator)


def grid_log_likelihood(raw: torch.Tensor, y: torch.Tensor, points: int) -> torch.Tensor:
    """``(E,)``: each stream's exact log-likelihood (the point-mass filter on ``GRID_BOUNDS``)."""
    return volatility_log_likelihood(raw, y, PRIOR_MEAN, PRIOR_VARIANCE, points, GRID_BOUNDS)


def offline_mle(y: torch.Tensor, points: int, iterations: int) -> tuple[torch.Tensor, float]:
    """``(E, 3)`` unconstrained MLE per stream (LBFGS from the truth), and the largest gradient
    entry left (of the log-likelihood per step)."""
    raw = unconstrained(TRUTH).expand(y.shape[0], -1).clone().requires_grad_(True)
    optimizer = torch.optim.LBFGS(
        [raw], lr=1.0, max_iter=iterations, tolerance_grad=1e-9, tolerance_change=1e-14,
        history_size=20, line_search_fn="strong_wolfe",
    )  # fmt: skip

    def closure() -> torch.Tensor:
        optimizer.zero_grad()
        loss = -grid_log_likelihood(raw, y, points).sum() / y.shape[1]
        loss.backward()
        return loss

    optimizer.step(closure)
    closure()
    return raw.detach(), raw.grad.abs().max().item()


def standard_errors(raw: torch.Tensor, y: torch.Tensor, points: int, step: float = 1e-4) -> torch.Tensor:
    """``(E, 3)`` statistical standard errors of ``(mu, phi, sigma)`` at the MLE ``raw``: the
    inverse Hessian of the log-likelihood (central differences of its gradient), carried to the
    natural coordinates by the delta method."""

    def gradient(at: torch.Tensor) -> torch.Tensor:
        at = at.clone().requires_grad_(True)
        (grad,) = torch.autograd.grad(grid_log_likelihood(at, y, points).sum(), [at])
        return grad

    columns = []
    for k in range(3):
        shift = torch.zeros_like(raw)
        shift[:, k] = step
        columns.append((gradient(raw + shift) - gradient(raw - shift)) / (2 * step))
    hessian = torch.stack(columns, -1)  # (E, 3, 3): d grad_i / d raw_k
    hessian = 0.5 * (hessian + hessian.mT)
    cov = torch.linalg.inv(-hessian)
    jacobian = torch.stack([torch.ones_like(raw[:, 0]), 1 - raw[:, 1].tanh().square(), raw[:, 2].exp()], -1)
    return cov.diagonal(dim1=-2, dim2=-1).sqrt() * jacobian


# ---------------------------------------------------------------------------- online


def run_online(
    estimator: str, start: torch.Tensor, y: torch.Tensor, args: argparse.Namespace
) -> torch.Tensor:
    """``(windows, E, 3)`` unconstrained values after every window, ``E = streams x draws``."""
    members = y.shape[0]
    mu, phi, sigma = start.tolist()
    dynamics = VolatilityDynamics(mu, phi, sigma, ensemble_size=members)
    pf = build_filter(
        dynamics=dynamics,
        measurement=VolatilityReturns(),
        prior=GaussianPrior(torch.tensor([PRIOR_MEAN]), torch.tensor([[PRIOR_VARIANCE]])),
        num_particles=args.particles,
        ess_threshold=1.0,
    )
    optimizer = make_optimizer(pf.parameters(), "adam", lr=args.lr)
    learner = OnlineLearner(
        pf,
        "ol_dpf",
        optimizer,
        window_length=args.window,
        options=LearningOptions(
            ensemble_size=members,
            elbo_options={"resampling_gradient": estimator},
            lr_scheduler=decreasing_step(optimizer, scale=args.k0, decay=0.6),
        ),
        records=Recording(record_parameters=lambda _learner: {"raw": dynamics.raw}),
    )
    stream = TensorDict({"observation": y.float().unsqueeze(-1)}, [members, y.shape[1]])
    result = learner.run(stream, generator=torch.Generator().manual_seed(args.learner_seed))
    return torch.stack([values["raw"] for values in result.parameters]).to(F64)


def summarise(
    estimate: torch.Tensor, mle: torch.Tensor, se_stat: torch.Tensor, draws: int
) -> dict[str, torch.Tensor]:
    """Per stream and parameter: the draws' mean's distance to the MLE in Monte Carlo standard
    errors (``|mean - MLE| / (sd / sqrt(draws))``) and in statistical ones."""
    natural_estimate = unconstrained_to_theta(estimate).view(-1, draws, 3)  # (S, R, 3)
    mean, spread = natural_estimate.mean(1), natural_estimate.std(1)
    target = unconstrained_to_theta(mle)
    return {
        "mean": mean,
        "mc_se": spread / math.sqrt(draws),
        "z_mc": (mean - target).abs() / (spread / math.sqrt(draws)),
        "z_stat": (mean - target).abs() / se_stat,
    }


def _stem(args: argparse.Namespace) -> str:
    """The streams and the reference's settings, for the MLE's cache file."""
    seeds = "-".join(map(str, args.seeds))
    return f"seeds{seeds}_T{args.steps}_grid{args.grid}_it{args.mle_iterations}"


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--seeds", type=int, nargs="+", default=list(range(10)))
    parser.add_argument("--steps", type=int, default=10000)
    parser.add_argument(
        "--estimators", nargs="+", default=["values", "stop_gradient", "paris"], choices=ESTIMATORS
    )
    parser.add_argument("--starts", nargs="+", default=["low", "high"], choices=list(STARTS))
    parser.add_argument("--draws", type=int, default=4, help="independent filters per stream")
    parser.add_argument("--particles", type=int, default=100)
    parser.add_argument("--window", type=int, default=10)
    parser.add_argument("--lr", type=float, default=0.02)
    parser.add_argument("--k0", type=float, default=50.0)
    parser.add_argument("--grid", type=int, default=120, help="grid points of the exact likelihood")
    parser.add_argument("--mle-iterations", type=int, default=100)
    parser.add_argument("--learner-seed", type=int, default=1)
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument(
        "--mle-cache", type=Path, default=None, help="a folder that keeps the offline MLE of a setting"
    )
    args = parser.parse_args()
    torch.set_num_threads(1)

    y = torch.stack([simulate(TRUTH, args.steps, seed) for seed in args.seeds])  # (S, T)
    started = time.perf_counter()
    cached = None if args.mle_cache is None else args.mle_cache / f"mle_{_stem(args)}.pt"
    if cached is not None and cached.exists():
        mle, left, se_stat = torch.load(cached).values()
    else:
        mle, left = offline_mle(y, args.grid, args.mle_iterations)
        se_stat = standard_errors(mle, y, args.grid)
        if cached is not None:
            cached.parent.mkdir(parents=True, exist_ok=True)
            torch.save({"mle": mle, "left": left, "se": se_stat}, cached)
    with torch.no_grad():
        best = grid_log_likelihood(mle, y, args.grid)
        finer = volatility_log_likelihood(mle, y, PRIOR_MEAN, PRIOR_VARIANCE, 3 * args.grid, (-10.0, 8.0))
    print(
        f"SV, seeds {args.seeds}, {args.steps} steps, N = {args.particles}, {args.draws} draws a "
        f"stream, windows of {args.window}, Adam {args.lr} (1 + k / {args.k0}) ** -0.6; grid MLE in "
        f"{time.perf_counter() - started:.0f} s (largest gradient entry left {left:.1e}; error against "
        f"a grid three times finer and wider at the MLE {(finer - best).abs().max():.1e} nats); "
        "MLE median (mu, phi, sigma) "
        f"{[round(v, 4) for v in unconstrained_to_theta(mle).median(0).values.tolist()]}, "
        "statistical s.e. median "
        f"{[round(v, 4) for v in se_stat.median(0).values.tolist()]}"
    )
    header = (
        "| estimator | start | mu, phi, sigma: MC s.e. (median) | within 2 MC s.e. of the MLE: mu, "
        "phi, sigma (seeds) | distance / MC s.e.: worst mu, phi, sigma | distance / statistical "
        "s.e.: median (worst) mu, phi, sigma | log-lik gap per step: median / worst | wall (s) |"
    )
    rows = [header, "| " + " | ".join(["---"] * 8) + " |"]
    per_seed: dict[str, dict] = {}
    replicated = y.repeat_interleave(args.draws, 0)  # member s * draws + r: stream s
    for estimator in args.estimators:
        for name in args.starts:
            started = time.perf_counter()
            record = run_online(estimator, torch.tensor(STARTS[name], dtype=F64), replicated, args)
            seconds = time.perf_counter() - started
            polyak = record[record.shape[0] // 2 :].mean(0)  # (E, 3) in the learned coordinates
            summary = summarise(polyak, mle, se_stat, args.draws)
            mean_raw = torch.stack(
                [summary["mean"][:, 0], summary["mean"][:, 1].atanh(), summary["mean"][:, 2].log()], -1
            )
            with torch.no_grad():
                gap = (best - grid_log_likelihood(mean_raw, y, args.grid)) / args.steps
            within = (summary["z_mc"] <= 2).sum(0).tolist()
            z_stat = summary["z_stat"]
            rows.append(
                f"| `{estimator}` | {name} | "
                + ", ".join(f"{v:.4f}" for v in summary["mc_se"].median(0).values.tolist())
                + f" | {', '.join(f'{w}/{len(args.seeds)}' for w in within)} | "
                + ", ".join(f"{v:.1f}" for v in summary["z_mc"].max(0).values.tolist())
                + " | "
                + ", ".join(
                    f"{m:.2f} ({w:.2f})"
                    for m, w in zip(z_stat.median(0).values.tolist(), z_stat.max(0).values.tolist())
                )
                + f" | {gap.median():.5f} / {gap.max():.5f} | {seconds:.0f} |"
            )
            print(rows[-1], flush=True)
            per_seed[f"{estimator} {name}"] = {
                "mean": summary["mean"].tolist(),
                "last": unconstrained_to_theta(record[-1]).view(-1, args.draws, 3).mean(1).tolist(),
                "mc_se": summary["mc_se"].tolist(),
                "gap": gap.tolist(),
                "seconds": seconds,
            }
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        stem = f"T{args.steps}_N{args.particles}"
        (args.out / f"{stem}.md").write_text("\n".join(rows) + "\n")
        (args.out / f"{stem}.json").write_text(
            json.dumps(
                {
                    "setup": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
                    "mle": unconstrained_to_theta(mle).tolist(),
                    "se_stat": se_stat.tolist(),
                    "per_seed": per_seed,
                },
                indent=1,
            )
        )


if __name__ == "__main__":
    main()
