"""The Nile's annual flow as a local level: a model of one's own, checked and learned online.

The annual flow of the Nile at Aswan, 1871-1970 (100 readings, in 10^8 m^3; it ships with
statsmodels), modelled as a level that wanders and is read with noise,

    x_t = x_{t-1} + N(0, q),    y_t = x_t + N(0, r),    x_0 ~ N(1000, 300^2),

with the dynamics and the measurement written as plain modules (``docs/model-protocol.md``).
The script checks the particle filter's log-likelihood against the exact Kalman filter's,
finds the offline maximum-likelihood (q, r), and learns (q, r) online from starts at 0.1x and
10x that answer with several gradient estimators and window lengths (``docs/howto-real-data.md``
explains the table)::

    python examples/nile_local_level.py           # the full table, about a minute on one thread
    python examples/nile_local_level.py --quick   # the tests' short form, a few seconds
    python examples/nile_local_level.py --learner-seeds 0 1 2 3 4   # each online row for 5 seeds

Needs statsmodels (``pip install -e ".[examples]"``).
"""

from __future__ import annotations

import argparse
import math
import time
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from oldpf_td import (
    GaussianPrior,
    LearningOptions,
    LGSSMParams,
    OnlineLearner,
    ParticleFilter,
    Recording,
    as_stream,
    build_filter,
    kalman_filter,
    scheduler_steps,
)

F64 = torch.float64
LOG_2PI = math.log(2 * math.pi)
PRIOR_MEAN, PRIOR_VARIANCE = 1000.0, 300.0**2  # x_0, one step before the 1871 reading


def load_nile() -> np.ndarray:
    """The Nile's annual flow at Aswan, 1871-1970: 100 readings (float64, 10^8 m^3)."""
    from statsmodels.datasets import nile

    return nile.load_pandas().data["volume"].to_numpy()


def gaussian_log_prob(residual: torch.Tensor, log_variance: torch.Tensor) -> torch.Tensor:
    """``log N(residual; 0, exp(log_variance))``, elementwise."""
    return -0.5 * (residual.square() / log_variance.exp() + log_variance + LOG_2PI)


class RandomWalkLevel(nn.Module):
    """The level's dynamics ``x_t = x_{t-1} + N(0, q)``, with ``log q`` learned.

    Args:
        q: the initial variance of a year's change of level.
    """

    state_dim = 1

    def __init__(self, q: float) -> None:
        super().__init__()
        self.log_q = nn.Parameter(torch.tensor(math.log(q), dtype=F64))

    def sample(self, x_prev: torch.Tensor) -> torch.Tensor:
        """A reparameterised draw of ``x_t`` for each particle, ``(B, N, 1)``."""
        return x_prev + (0.5 * self.log_q).exp() * torch.randn_like(x_prev)

    def log_prob(self, x: torch.Tensor, x_prev: torch.Tensor) -> torch.Tensor:
        """``log p(x[b, i] | x_prev[b, i])``, ``(B, N)``."""
        return gaussian_log_prob(x - x_prev, self.log_q).sum(-1)

    def pairwise_log_prob(self, x: torch.Tensor, x_prev: torch.Tensor) -> torch.Tensor:
        """``log p(x[b, i] | x_prev[b, j])`` for every pair, ``(B, N, M)`` (the ``marginal`` gradient)."""
        return gaussian_log_prob(x[:, :, None, :] - x_prev[:, None, :, :], self.log_q).sum(-1)


class NoisyReading(nn.Module):
    """The measurement ``y_t = x_t + N(0, r)``, with ``log r`` learned.

    Args:
        r: the initial variance of a reading's error.
    """

    state_dim, obs_dim = 1, 1

    def __init__(self, r: float) -> None:
        super().__init__()
        self.log_r = nn.Parameter(torch.tensor(math.log(r), dtype=F64))

    def log_prob(self, y: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """``log p(y[b] | x[b, i])``, ``(B, N)``."""
        return gaussian_log_prob(y[:, None, :] - x, self.log_r).sum(-1)


def level_prior() -> GaussianPrior:
    """The prior of ``x_0``: ``N(1000, 300^2)``, the flow's scale guessed before the readings."""
    return GaussianPrior(torch.tensor([PRIOR_MEAN], dtype=F64), torch.tensor([[PRIOR_VARIANCE]], dtype=F64))


def local_level_filter(q: float, r: float, num_particles: int) -> ParticleFilter:
    """A bootstrap particle filter of the local level at ``(q, r)``."""
    return build_filter(
        dynamics=RandomWalkLevel(q),
        measurement=NoisyReading(r),
        prior=level_prior(),
        num_particles=num_particles,
    )


# ---- the exact references ----------------------------------------------------------------


def windowed_log_likelihood(
    flow: np.ndarray, log_q: torch.Tensor, log_r: torch.Tensor, window_length: int
) -> torch.Tensor:
    """The exact log-likelihood as the online learner's windows see it (differentiable).

    The sum over windows of ``log p(y_window | y_before)``, each window filtered (exactly, by
    the Kalman filter) from the filtering distribution at its start, held constant as the
    carried cloud is (detached). Its value is the exact ``log p(y_1:T)``; its gradient is the
    truncated one the windows' ELBO estimates, and it is the full gradient for one window
    (``window_length >= T``).
    """
    observations = as_stream(flow, dtype=F64)["observation"]
    mean, cov = torch.tensor([PRIOR_MEAN], dtype=F64), torch.tensor([[PRIOR_VARIANCE]], dtype=F64)
    one = torch.ones(1, 1, dtype=F64)
    total = torch.zeros((), dtype=F64)
    for start in range(0, len(flow), window_length):
        params = LGSSMParams(one, log_q.exp().reshape(1, 1), one, log_r.exp().reshape(1, 1), mean, cov)
        window = kalman_filter(params, observations[:, start : start + window_length])
        total = total + window.log_likelihood[0]
        mean, cov = window.means[0, -1].detach(), window.covs[0, -1].detach()
    return total


def kalman_log_likelihood(flow: np.ndarray, log_q: torch.Tensor, log_r: torch.Tensor) -> torch.Tensor:
    """The exact ``log p(y_1:T)`` of the local level (differentiable in ``log q``, ``log r``)."""
    return windowed_log_likelihood(flow, log_q, log_r, window_length=len(flow))


def windowed_fixed_point(
    flow: np.ndarray, window_length: int, start: tuple[float, float]
) -> tuple[float, float]:
    """Where the exact windowed gradient (:func:`windowed_log_likelihood`'s) vanishes: the
    ``(q, r)`` that online learning with windows of ``window_length`` settles at, without
    Monte Carlo error (a root of the 2-d gradient by Newton's method with a finite-difference
    Jacobian, from ``start``)."""

    def gradient(theta: torch.Tensor) -> torch.Tensor:
        log_q, log_r = theta.clone().requires_grad_(True).unbind()
        return torch.stack(
            torch.autograd.grad(windowed_log_likelihood(flow, log_q, log_r, window_length), [log_q, log_r])
        )

    theta, step = torch.tensor([math.log(start[0]), math.log(start[1])], dtype=F64), 1e-5
    for _ in range(20):
        g = gradient(theta)
        jacobian = torch.stack([(gradient(theta + step * e) - g) / step for e in torch.eye(2, dtype=F64)], -1)
        newton = torch.linalg.solve(jacobian, g).clamp(-1.0, 1.0)
        theta = theta - newton
        if newton.abs().max() < 1e-7:
            break
    q, r = theta.exp().tolist()
    return q, r


def exact_log_likelihood(flow: np.ndarray, q: float, r: float) -> float:
    """The exact log-likelihood at ``(q, r)``."""
    return kalman_log_likelihood(
        flow, torch.tensor(math.log(q), dtype=F64), torch.tensor(math.log(r), dtype=F64)
    ).item()


def maximum_likelihood(flow: np.ndarray) -> tuple[float, float, float]:
    """The offline maximum-likelihood ``(q, r)`` and the log-likelihood there (L-BFGS on the
    exact log-likelihood over ``log q`` and ``log r``, from the series' variance)."""
    start = math.log(float(np.var(np.diff(flow))) / 3)
    log_q = torch.tensor(start, dtype=F64, requires_grad=True)
    log_r = torch.tensor(start, dtype=F64, requires_grad=True)
    optimizer = torch.optim.LBFGS(
        [log_q, log_r], max_iter=200, tolerance_grad=1e-9, line_search_fn="strong_wolfe"
    )

    def closure() -> torch.Tensor:
        optimizer.zero_grad()
        loss = -kalman_log_likelihood(flow, log_q, log_r)
        loss.backward()
        return loss

    optimizer.step(closure)
    q, r = log_q.exp().item(), log_r.exp().item()
    return q, r, exact_log_likelihood(flow, q, r)


def particle_log_likelihoods(
    flow: np.ndarray, q: float, r: float, num_particles: int, runs: int, seed: int
) -> torch.Tensor:
    """``runs`` independent particle estimates of ``log p(y_1:T)`` at ``(q, r)`` (one seeded call)."""
    pf = local_level_filter(q, r, num_particles)
    stream = as_stream(flow, like=pf, copies=runs)  # (runs, T, 1): independent clouds
    with torch.no_grad():
        outputs, _ = pf.filter(stream, generator=torch.Generator().manual_seed(seed))
    return outputs["log_evidence"].sum(-1)


# ---- online learning ---------------------------------------------------------------------


@dataclass(frozen=True)
class OnlineSetting:
    """One online run: the gradient estimator, the window and the optimiser's schedule.

    Attributes:
        resampling_gradient: ``values``, ``stop_gradient``, ``marginal``, ``recursive`` or
            ``paris``.
        window_length: ``L``, the steps of a window (one optimiser step each).
        passes: the passes over the 100 readings.
        learning_rate: Adam's rate on ``log q`` and ``log r`` at the start, decayed
            geometrically to a tenth by the last step.
        num_particles: ``N``.
        streams: independent clouds over the same readings, averaged in each gradient.
    """

    resampling_gradient: str
    window_length: int
    passes: int
    learning_rate: float
    num_particles: int = 100
    streams: int = 4


def learn_online(
    flow: np.ndarray, q: float, r: float, setting: OnlineSetting, seed: int
) -> tuple[float, float]:
    """Learn ``(q, r)`` online from the start ``(q, r)``.

    Returns:
        The end values: ``(q, r)`` averaged (in logs) over the second half of the optimiser's
        steps, which removes most of the last steps' jitter (Polyak-Ruppert averaging).
    """
    pf = local_level_filter(q, r, setting.num_particles)
    optimizer = torch.optim.Adam(pf.parameters(), lr=setting.learning_rate)
    steps = scheduler_steps(len(flow), setting.window_length, passes=setting.passes)
    decay = torch.optim.lr_scheduler.ExponentialLR(optimizer, gamma=0.1 ** (1 / steps))
    learned = [name for name, _ in pf.named_parameters()]  # log q, log r
    learner = OnlineLearner(
        pf,
        "ol_dpf",
        optimizer,
        window_length=setting.window_length,
        options=LearningOptions(
            elbo_options={"resampling_gradient": setting.resampling_gradient}, lr_scheduler=decay
        ),
        records=Recording(record_parameters=learned),
    )
    stream = as_stream(flow, like=pf, copies=setting.streams)
    result = learner.run(stream, passes=setting.passes, generator=torch.Generator().manual_seed(seed))
    history = torch.stack([result.parameter_history(name) for name in learned], -1)  # (steps, 2)
    q_end, r_end = history[steps // 2 :].mean(0).exp().tolist()
    return q_end, r_end


# ---- the table ---------------------------------------------------------------------------

#: The full table's runs (about a minute on one thread in all) and the tests' short form.
FULL = (
    OnlineSetting("values", 10, passes=30, learning_rate=0.2),
    OnlineSetting("stop_gradient", 10, passes=30, learning_rate=0.2),
    OnlineSetting("marginal", 10, passes=30, learning_rate=0.2),
    OnlineSetting("recursive", 10, passes=30, learning_rate=0.2),
    OnlineSetting("paris", 10, passes=30, learning_rate=0.2),
    OnlineSetting("values", 50, passes=60, learning_rate=0.3),
    OnlineSetting("stop_gradient", 50, passes=60, learning_rate=0.3),
)
QUICK = (OnlineSetting("stop_gradient", 10, passes=10, learning_rate=0.2),)
STARTS = (0.1, 10.0)  # the online runs start at these multiples of the MLE


@dataclass(frozen=True)
class Row:
    """One row of the table: where a way of learning ends, against the offline MLE.

    Attributes:
        gradient: the resampling gradient (or the exact windowed Kalman gradient's fixed point).
        window_length: ``L``.
        start: the multiple of the MLE the run started from (``nan``: no start, a fixed point).
        q_ratio: the end ``q`` over the MLE's.
        r_ratio: the end ``r`` over the MLE's.
        gap: the exact log-likelihood at the MLE minus that at the end values, in nats.
    """

    gradient: str
    window_length: int
    start: float
    q_ratio: float
    r_ratio: float
    gap: float


@dataclass
class Results:
    """What :func:`main` printed.

    Attributes:
        q_mle: the offline MLE's ``q``.
        r_mle: its ``r``.
        best: the exact log-likelihood there.
        particle_estimates: independent particle estimates of it (``N = 1000``).
        rows: the table.
    """

    q_mle: float
    r_mle: float
    best: float
    particle_estimates: torch.Tensor
    rows: list[Row]


def table_row(flow: np.ndarray, results: Results, setting: tuple[str, int, float], q: float, r: float) -> Row:
    """The row of a run that ended at ``(q, r)``; ``setting`` is ``(gradient, L, start)``."""
    gap = results.best - exact_log_likelihood(flow, q, r)
    return Row(*setting, q / results.q_mle, r / results.r_mle, gap)


def print_row(row: Row, seconds: float) -> None:
    """Print one row of the table."""
    start = "-" if math.isnan(row.start) else f"{row.start:g}"
    print(
        f"{row.gradient:>23} {row.window_length:>3} {start:>5} {row.q_ratio:>9.3f} {row.r_ratio:>9.3f} "
        f"{row.gap:>10.3f} {seconds:>5.1f}"
    )


def statsmodels_log_likelihood(flow: np.ndarray, q: float, r: float) -> float:
    """statsmodels' exact log-likelihood of the same model, its conventions matched to ours.

    Its initial state is that of the first reading, so it takes the prior of ``x_0`` pushed one
    step (variance ``P0 + q``); and it leaves the first reading out of the likelihood unless
    ``loglikelihood_burn`` is 0.
    """
    from statsmodels.tsa.statespace.structural import UnobservedComponents

    model = UnobservedComponents(flow, "llevel")
    model.initialize_known(np.array([PRIOR_MEAN]), np.array([[PRIOR_VARIANCE + q]]))
    model.ssm.loglikelihood_burn = 0
    return float(model.loglike(np.array([r, q])))  # its order: (irregular, level)


def references(flow: np.ndarray) -> Results:
    """The MLE and the particle filter's log-likelihood there, printed; the table still empty."""
    q_mle, r_mle, best = maximum_likelihood(flow)
    print(f"offline MLE: q = {q_mle:.0f}, r = {r_mle:.0f}, exact log-likelihood {best:.3f}")
    peer = statsmodels_log_likelihood(flow, q_mle, r_mle)
    print(f"statsmodels' Kalman filter on the same model there: {peer:.3f} (ours {best - peer:+.1e} from it)")
    estimates = particle_log_likelihoods(flow, q_mle, r_mle, num_particles=1000, runs=20, seed=0)
    spread = estimates.std().item()
    print(
        f"particle filter at the MLE, N = 1000, 20 runs: mean {estimates.mean():.3f}, sd {spread:.3f} "
        f"(+-{spread / math.sqrt(len(estimates)):.3f} on the mean); exact {best:.3f}"
    )
    return Results(q_mle, r_mle, best, estimates, [])


def main(quick: bool = False, learner_seeds: tuple[int, ...] = (0,)) -> Results:
    """Print the checks and the table, and return them (``quick``: the tests' short form;
    ``learner_seeds``: the seeds of each online row's draws, one row each, in turn)."""
    flow = load_nile()
    results = references(flow)
    header = ("gradient", "L", "start", "q / q_mle", "r / r_mle", "gap (nats)", "s")
    print("\n" + " ".join(f"{name:>{width}}" for name, width in zip(header, (23, 3, 5, 9, 9, 10, 5))))
    for window_length in (10, 50):
        started = time.perf_counter()
        q, r = windowed_fixed_point(flow, window_length, start=(results.q_mle, results.r_mle))
        results.rows.append(
            table_row(flow, results, ("exact windowed (Kalman)", window_length, math.nan), q, r)
        )
        print_row(results.rows[-1], time.perf_counter() - started)
    for setting in QUICK if quick else FULL:
        for factor in STARTS:
            for seed in learner_seeds:
                started = time.perf_counter()
                q, r = learn_online(flow, factor * results.q_mle, factor * results.r_mle, setting, seed=seed)
                where = (setting.resampling_gradient, setting.window_length, factor)
                results.rows.append(table_row(flow, results, where, q, r))
                print_row(results.rows[-1], time.perf_counter() - started)
    return results


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="the tests' short form")
    parser.add_argument("--learner-seeds", type=int, nargs="+", default=[0], help="one online row per seed")
    arguments = parser.parse_args()
    main(arguments.quick, tuple(arguments.learner_seeds))
