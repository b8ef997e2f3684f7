"""Online maximum likelihood on the LGSSM: does each estimator end at the offline estimate?

    OMP_NUM_THREADS=1 python studies/lgssm_convergence.py --d 2 --seeds 0 1 2 3 4 5 6 7 8 9 \\
        --steps 5000 --out docs/results/data/lgssm_convergence

The truth is ``lgssm_params(d, "pretrain", "paper")`` (``A = 0.42 ** (|i - j| + 1)``,
``Q = I``, ``C = 0.5 I``, ``R = 0.1 I``, ``x_0 ~ N(0, I)``): an observation that a bootstrap
filter of 100 particles weighs without collapse. Seed ``k`` simulates one stream of
``--steps`` steps (``torch.Generator().manual_seed(k)``); all seeds run at once as the members
of one ensemble (``ensemble_size = len(seeds)``), a bootstrap filter of ``--particles``
particles per member, resampling every step, windows of ``--window`` with the particles carried.

Learned, in the known linear Gaussian form (``learned_linear_gaussian``, log-scale noises): the
transition ``A``, the process noise and the observation noise (diagonal); ``C`` and the prior
are fixed at the truth. Each run starts from ``A``, and both noises' standard deviations, at
``--starts`` times the truth (0.5x and 2x). Adam (``--lr``) with the decreasing step
``lr (1 + k / k0) ** -decay`` (``k`` the window, ``--k0``, ``--decay`` 0.6; 0: a constant
step) through ``OnlineLearner``'s
``lr_scheduler``; the parameter values after every window are recorded, and the table gives
both the last iterate and the Polyak average of the iterates of the second half of the stream.

The reference is the offline maximum-likelihood estimate on the same stream: the exact Kalman
log-likelihood maximised by LBFGS in float64 (same parameterisation: ``A``, log standard
deviations). Per estimator, start and iterate the table gives, over seeds, the median and
worst relative error ``||X - X_MLE||_F / ||X_MLE||_F`` of ``A``, ``Q`` and ``R`` (covariances),
the gap of exact log-likelihood per step on the whole stream (``(l(MLE) - l(online)) / T``,
in nats), and the wall time. Estimators: the particle filter's ``values``, ``stop_gradient``,
``marginal``, ``recursive`` and ``paris`` (``--backward-draws`` K, accept-reject backward draws)
resampling gradients, and ``kalman_window``: the exact gradient of
each window's Kalman log-likelihood given the window-start filtering distribution held fixed
(the truncation alone, with no Monte Carlo error), with the same optimiser and schedule.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import torch
from tensordict import TensorDict
from torch import nn

from oldpf_td.data.kalman import kalman_filter
from oldpf_td.data.lgssm import lgssm_params, simulate_lgssm
from oldpf_td.modules.filter import build_filter
from oldpf_td.modules.learned_linear_gaussian import (
    LinearGaussianProposal,
    learned_linear_gaussian,
    linear_gaussian_values,
)
from oldpf_td.modules.linear_gaussian import LGSSMParams
from oldpf_td.modules.priors import GaussianPrior
from oldpf_td.online import LearningOptions, OnlineLearner, Recording
from oldpf_td.optim import decreasing_step, make_optimizer

GROUPS = ("transition", "process_noise", "observation_noise")
ESTIMATORS = ("values", "stop_gradient", "marginal", "recursive", "paris", "kalman_window")
#: The issue's targets: each group within this relative error of the MLE, and the gap per step.
TARGET_ERROR, TARGET_GAP = 0.10, 0.001
LOG_2PI = 1.8378770664093453
F64 = torch.float64
#: Relative change of the filtering covariance below which it is taken as converged.
STEADY = 1e-15

Values = dict[str, torch.Tensor]


def _start(truth: LGSSMParams, factor: float, max_radius: float | None = None) -> LGSSMParams:
    """``A`` and both noises' standard deviations at ``factor`` times the truth; with
    ``max_radius``, ``factor A`` scaled down to that spectral radius where it exceeds it (at
    d = 5, ``2 A`` has radius 1.67: an explosive start whose particles overflow float32)."""
    transition = factor * truth.transition
    if max_radius is not None:
        radius = torch.linalg.eigvals(transition.double()).abs().max().item()
        if radius > max_radius:
            transition = transition * (max_radius / radius)
    return dataclasses.replace(
        truth,
        transition=transition,
        transition_cov=factor**2 * truth.transition_cov,
        emission_cov=factor**2 * truth.emission_cov,
    )


def _streams(truth: LGSSMParams, seeds: list[int], steps: int) -> torch.Tensor:
    """``(E, T, d)`` observations: row ``k`` is seed ``seeds[k]``'s stream, whatever the others."""
    rows = [
        simulate_lgssm(truth, 1, steps, generator=torch.Generator().manual_seed(seed))["observation"]
        for seed in seeds
    ]
    return torch.cat(rows)


class BatchedLinearGaussian(nn.Module):
    """Per-member ``A`` ``(E, d, d)`` and log standard deviations of ``Q`` and ``R`` ``(E, d)``
    (the parameterisation of ``learned_linear_gaussian(..., noise_parameterisation="log")``), with
    ``C`` and the prior fixed: the exact Kalman filter of ``E`` models on ``E`` streams at once
    (:func:`~oldpf_td.data.kalman.kalman_filter` takes one model)."""

    def __init__(self, start: LGSSMParams, members: int) -> None:
        super().__init__()
        start = start.to(F64)
        self.transition = nn.Parameter(start.transition.expand(members, -1, -1).clone())
        self.log_q = nn.Parameter(start.transition_cov.diagonal().log().mul(0.5).expand(members, -1).clone())
        self.log_r = nn.Parameter(start.emission_cov.diagonal().log().mul(0.5).expand(members, -1).clone())
        self.fixed = start

    def values(self) -> Values:
        """The members' ``A``, ``Q`` and ``R`` (covariances), detached, by :data:`GROUPS`."""
        with torch.no_grad():
            return {
                "transition": self.transition.clone(),
                "process_noise": torch.diag_embed(self.log_q.mul(2).exp()),
                "observation_noise": torch.diag_embed(self.log_r.mul(2).exp()),
            }

    def initial(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The prior's mean ``(E, d)`` and covariance ``(E, d, d)``."""
        members = self.transition.shape[0]
        return (
            self.fixed.initial_mean.expand(members, -1),
            self.fixed.initial_cov.expand(members, -1, -1),
        )

    def forward(
        self, y: torch.Tensor, mean: torch.Tensor, cov: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Exact log-likelihood ``(E,)`` of ``y`` ``(E, T, d)`` from the filtering distribution
        ``N(mean, cov)`` of the step before, and the final filtering mean and covariance.

        Step by step until the filtering covariance has converged (to :data:`STEADY`, relative),
        then in the steady state: the mean's recursion ``m_t = (I - K C) A m_{t-1} + K y_t`` as
        one prefix sum (:func:`linear_recursion`), the innovations and their log-densities at
        once. The covariances do not depend on ``y``, so the steady state is exact to rounding.
        """
        a, c = self.transition, self.fixed.emission
        q, r = torch.diag_embed(self.log_q.mul(2).exp()), torch.diag_embed(self.log_r.mul(2).exp())
        total = torch.zeros(y.shape[0], dtype=F64)
        eye = torch.eye(a.shape[-1], dtype=F64)
        for t in range(y.shape[1]):
            previous = cov.detach()
            predicted = a @ cov @ a.mT + q
            s = c @ predicted @ c.T + r
            chol = torch.linalg.cholesky(0.5 * (s + s.mT))
            gain = torch.cholesky_solve(c @ predicted, chol).mT
            i_kc = eye - gain @ c
            cov = i_kc @ predicted @ i_kc.mT + gain @ r @ gain.mT
            cov = 0.5 * (cov + cov.mT)
            if bool((cov.detach() - previous).abs().max() <= STEADY * previous.abs().max()):
                break  # step t and all after it have this gain
            mean = (a @ mean.unsqueeze(-1)).squeeze(-1)
            resid = y[:, t] - mean @ c.T
            total = total + _log_density(resid, chol)
            mean = mean + (gain @ resid.unsqueeze(-1)).squeeze(-1)
        else:
            return total, mean, cov
        rest = y[:, t:]
        means = linear_recursion(i_kc @ a, rest @ gain.mT, mean)  # m_t .. m_T
        before = torch.cat([mean.unsqueeze(1), means[:, :-1]], dim=1)
        resid = rest - before @ (c @ a).mT
        total = total + _log_density(resid, chol.unsqueeze(1)).sum(1)
        return total, means[:, -1], cov


def _log_density(resid: torch.Tensor, chol: torch.Tensor) -> torch.Tensor:
    """``log N(resid; 0, S)`` with ``S = chol chol^T``, over the last dimension."""
    white = torch.linalg.solve_triangular(chol, resid.unsqueeze(-1), upper=False).squeeze(-1)
    log_det = 2.0 * chol.diagonal(dim1=-2, dim2=-1).log().sum(-1)
    return -0.5 * (resid.shape[-1] * LOG_2PI + log_det + white.square().sum(-1))


def linear_recursion(f: torch.Tensor, u: torch.Tensor, x0: torch.Tensor) -> torch.Tensor:
    """``x_t = f x_{t-1} + u_t`` for ``t = 1..T`` from ``x0``: ``(E, T, d)``, as a prefix sum in
    ``log2 T`` vectorised passes (after the pass of shift ``s``, ``x_t = sum_{j < 2 s} f^j u_{t-j}``).

    >>> f = torch.tensor([[[0.5]]], dtype=F64)
    >>> linear_recursion(f, torch.ones(1, 4, 1, dtype=F64), torch.zeros(1, 1, dtype=F64)).flatten().tolist()
    [1.0, 1.5, 1.75, 1.875]
    """
    first = u[:, :1] + (f @ x0.unsqueeze(-1)).mT
    x, power, shift = torch.cat([first, u[:, 1:]], dim=1), f, 1
    while shift < x.shape[1]:
        shifted = torch.cat([torch.zeros_like(x[:, :shift]), x[:, :-shift]], dim=1)
        x = x + shifted @ power.mT
        power, shift = power @ power, 2 * shift
    return x


def offline_mle(truth: LGSSMParams, y: torch.Tensor, iterations: int) -> tuple[Values, float]:
    """Each member's maximum of the exact log-likelihood on its stream (LBFGS from the truth),
    and the largest gradient entry left (of the log-likelihood per step)."""
    model = BatchedLinearGaussian(truth, y.shape[0])
    optimizer = torch.optim.LBFGS(
        model.parameters(), lr=1.0, max_iter=iterations, tolerance_grad=1e-9, tolerance_change=1e-14,
        history_size=20, line_search_fn="strong_wolfe",
    )  # fmt: skip

    def closure() -> torch.Tensor:
        optimizer.zero_grad()
        loss = -model(y, *model.initial())[0].sum() / y.shape[1]
        loss.backward()
        return loss

    optimizer.step(closure)
    closure()
    left = max(p.grad.abs().max().item() for p in model.parameters())
    return model.values(), left


def library_log_likelihood(truth: LGSSMParams, values: Values, y: torch.Tensor) -> torch.Tensor:
    """``(E,)``: each member's exact log-likelihood of its stream under its values, through the
    library's :func:`~oldpf_td.data.kalman.kalman_filter` (a step-by-step loop: slow on long
    streams, the check of :meth:`BatchedLinearGaussian.forward`)."""
    out = []
    for k in range(y.shape[0]):
        model = dataclasses.replace(
            truth.to(F64),
            transition=values["transition"][k].to(F64),
            transition_cov=values["process_noise"][k].to(F64),
            emission_cov=values["observation_noise"][k].to(F64),
        )
        out.append(kalman_filter(model, y[k : k + 1]).log_likelihood[0])
    return torch.stack(out)


def exact_log_likelihood(truth: LGSSMParams, values: Values, y: torch.Tensor) -> torch.Tensor:
    """``(E,)``: each member's exact log-likelihood of its stream under its values."""
    model = BatchedLinearGaussian(truth, y.shape[0])
    with torch.no_grad():
        model.transition.copy_(values["transition"])
        model.log_q.copy_(values["process_noise"].diagonal(dim1=-2, dim2=-1).log().mul(0.5))
        model.log_r.copy_(values["observation_noise"].diagonal(dim1=-2, dim2=-1).log().mul(0.5))
        return model(y, *model.initial())[0]


def run_particle(
    estimator: str, start: LGSSMParams, y: torch.Tensor, args: argparse.Namespace
) -> list[Values]:
    """The values after every window of ``OnlineLearner`` with ``estimator`` (float32 filter)."""
    members = y.shape[0]
    dynamics, measurement = learned_linear_gaussian(
        start, members, learn=GROUPS, noise_parameterisation="log"
    )
    pf = build_filter(
        dynamics=dynamics,
        measurement=measurement,
        proposal=LinearGaussianProposal(dynamics, measurement) if args.proposal == "optimal" else None,
        prior=GaussianPrior(start.initial_mean, start.initial_cov),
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
            elbo_options={"resampling_gradient": estimator}
            | ({"backward_draws": args.backward_draws} if estimator == "paris" else {}),
            lr_scheduler=decreasing_step(optimizer, scale=args.k0, decay=args.decay),
        ),
        records=Recording(record_parameters=lambda _learner: linear_gaussian_values(dynamics, measurement)),
    )
    stream = TensorDict({"observation": y.float()}, [members, y.shape[1]])
    return learner.run(stream, generator=torch.Generator().manual_seed(args.learner_seed)).parameters


def run_kalman_window(start: LGSSMParams, y: torch.Tensor, args: argparse.Namespace) -> list[Values]:
    """The values after every window of the exact windowed gradient (float64)."""
    model = BatchedLinearGaussian(start, y.shape[0])
    optimizer = make_optimizer(model.parameters(), "adam", lr=args.lr)
    scheduler = decreasing_step(optimizer, scale=args.k0, decay=args.decay)
    mean, cov = model.initial()
    record: list[Values] = []
    for begin in range(0, y.shape[1], args.window):
        window = y[:, begin : begin + args.window]
        log_likelihood, mean, cov = model(window, mean.detach(), cov.detach())
        optimizer.zero_grad()
        (-log_likelihood.sum() / window.shape[1]).backward()
        optimizer.step()
        scheduler.step()
        record.append(model.values())
    return record


def relative_errors(values: Values, reference: Values) -> dict[str, torch.Tensor]:
    """``(E,)`` relative Frobenius error of each group against ``reference``."""
    return {
        group: (values[group].to(F64) - reference[group]).flatten(1).norm(dim=1)
        / reference[group].flatten(1).norm(dim=1)
        for group in GROUPS
    }


def polyak(record: list[Values]) -> Values:
    """The mean of the iterates of the second half of the stream."""
    half = record[len(record) // 2 :]
    return {group: torch.stack([v[group].to(F64) for v in half]).mean(0) for group in GROUPS}


def _trace(x: torch.Tensor) -> torch.Tensor:
    return x.diagonal(dim1=-2, dim2=-1).sum(-1)


def _median_worst(x: torch.Tensor, fmt: str) -> str:
    return f"{format(x.median().item(), fmt)} / {format(x.max().item(), fmt)}"


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--d", type=int, default=2)
    parser.add_argument("--seeds", type=int, nargs="+", default=list(range(10)))
    parser.add_argument("--steps", type=int, default=5000)
    parser.add_argument("--estimators", nargs="+", default=list(ESTIMATORS), choices=ESTIMATORS)
    parser.add_argument("--starts", type=float, nargs="+", default=[0.5, 2.0])
    parser.add_argument(
        "--max-radius", type=float, default=None, help="cap the start's spectral radius of A (default: none)"
    )
    parser.add_argument("--particles", type=int, default=100)
    parser.add_argument(
        "--proposal",
        choices=("bootstrap", "optimal"),
        default="bootstrap",
        help="the particle filters' proposal: the transition, or the locally optimal p(x_t | x_t-1, y_t)",
    )
    parser.add_argument("--window", type=int, default=10)
    parser.add_argument("--lr", type=float, default=0.02, help="Adam's first step")
    parser.add_argument("--k0", type=float, default=50.0, help="the schedule's scale, in windows")
    parser.add_argument("--decay", type=float, default=0.6, help="the step's decay exponent (0: constant)")
    parser.add_argument("--backward-draws", type=int, default=2, help="paris: K backward draws")
    parser.add_argument("--mle-iterations", type=int, default=200)
    parser.add_argument(
        "--check-members", type=int, default=2, help="members whose MLE log-likelihood kalman_filter checks"
    )
    parser.add_argument("--learner-seed", type=int, default=1)
    parser.add_argument("--out", type=Path, default=None, help="folder for the table and per-seed JSON")
    args = parser.parse_args()
    torch.set_num_threads(1)
    truth = lgssm_params(args.d, "pretrain", "paper")
    y = _streams(truth, args.seeds, args.steps).to(F64)

    tic = time.perf_counter()
    mle, left = offline_mle(truth, y, args.mle_iterations)
    mle_log_lik = exact_log_likelihood(truth, mle, y)
    check = library_log_likelihood(truth, mle, y[: args.check_members])
    torch.testing.assert_close(mle_log_lik[: args.check_members], check, rtol=1e-10, atol=1e-8)
    truth_error = relative_errors({g: v.unsqueeze(0) for g, v in _truth_values(truth).items()}, mle)
    header = (
        f"d = {args.d}, seeds {args.seeds}, {args.steps} steps, N = {args.particles}, windows of "
        f"{args.window}, Adam lr {args.lr} (1 + k / {args.k0}) ** -{args.decay}, paris K = "
        f"{args.backward_draws}, {args.proposal} proposal"
        + (f"; the start's A capped at spectral radius {args.max_radius}" if args.max_radius else "")
        + "; offline MLE in "
        f"{time.perf_counter() - tic:.0f} s (largest gradient entry left {left:.1e}); truth vs MLE: "
        + ", ".join(f"{g} {_median_worst(e, '.3f')}" for g, e in truth_error.items())
    )
    print(header, flush=True)
    rows = [
        "| estimator | start | iterate | A: median / worst | Q: median / worst | R: median / worst "
        "| Q, R over the MLE's (trace ratio, median) | log-lik gap per step: median / worst "
        "| seeds within 10%: A, Q, R | seeds gap <= 0.001 | seeds on every target | wall (s) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    per_seed: dict[str, dict] = {}
    print("\n".join(rows), flush=True)
    for estimator in args.estimators:
        for factor in args.starts:
            start = _start(truth, factor, args.max_radius)
            tic = time.perf_counter()
            if estimator == "kalman_window":
                record = run_kalman_window(start, y, args)
            else:
                record = run_particle(estimator, start, y, args)
            wall = time.perf_counter() - tic
            for iterate, values in (("last", record[-1]), ("Polyak", polyak(record))):
                errors = relative_errors(values, mle)
                gap = (mle_log_lik - exact_log_likelihood(truth, values, y)) / args.steps
                ratios = {g: _trace(values[g].to(F64)) / _trace(mle[g]) for g in GROUPS}
                within = {g: errors[g] <= TARGET_ERROR for g in GROUPS}
                close = gap <= TARGET_GAP
                every = close & torch.stack(list(within.values())).all(0)
                row = (
                    f"| `{estimator}` | {factor:g}x | {iterate} | "
                    + " | ".join(_median_worst(errors[g], ".3f") for g in GROUPS)
                    + f" | {ratios['process_noise'].median():.2f}, {ratios['observation_noise'].median():.2f}"
                    + f" | {_median_worst(gap, '.4f')} | "
                    + ", ".join(str(int(within[g].sum())) for g in GROUPS)
                    + f" | {int(close.sum())} | {int(every.sum())} | {wall:.0f} |"
                )
                rows.append(row)
                print(row, flush=True)
                per_seed[f"{estimator} {factor:g}x {iterate}"] = {
                    **{g: errors[g].tolist() for g in GROUPS},
                    **{f"{g}_trace_ratio": ratios[g].tolist() for g in GROUPS},
                    "log_lik_gap_per_step": gap.tolist(),
                    "on_every_target": every.tolist(),
                    "wall_s": wall,
                }
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        name = f"d{args.d}_T{args.steps}" + (f"_N{args.particles}" if args.particles != 100 else "")
        name += "_optimal" if args.proposal == "optimal" else ""
        (args.out / f"{name}.md").write_text(header + "\n\n" + "\n".join(rows) + "\n")
        (args.out / f"{name}.json").write_text(
            json.dumps({"setup": vars(args) | {"out": str(args.out)}, "per_seed": per_seed}, indent=1)
        )


def _truth_values(truth: LGSSMParams) -> Values:
    return {
        "transition": truth.transition.to(F64),
        "process_noise": truth.transition_cov.to(F64),
        "observation_noise": truth.emission_cov.to(F64),
    }


if __name__ == "__main__":
    main()
