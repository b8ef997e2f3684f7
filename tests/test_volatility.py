"""The stochastic-volatility model and its exact reference, the point-mass filter: the grid
against the Kalman filter, the grid against itself refined, and the carried scores (``paris``,
``recursive``) of a nonlinear, non-Gaussian model against the exact score (autograd through the
grid filter)."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

from oldpf_td.data.kalman import kalman_filter
from oldpf_td.data.point_mass import point_mass_log_likelihood
from oldpf_td.modules.filter import build_filter
from oldpf_td.modules.linear_gaussian import LGSSMParams
from oldpf_td.modules.priors import GaussianPrior
from oldpf_td.modules.volatility import (
    VolatilityDynamics,
    VolatilityReturns,
    simulate_volatility,
    theta_to_unconstrained,
    volatility_log_likelihood,
)
from oldpf_td.objectives import OnlineELBOLoss

F64 = torch.float64
TRUTH = (-1.0, 0.95, 0.3)


def _gaussian(z: torch.Tensor, variance: float) -> torch.Tensor:
    return -0.5 * (z.square() / variance + math.log(2 * math.pi * variance))


def _returns(steps: int, seed: int) -> torch.Tensor:
    """One simulated stream ``(1, steps)`` of the model at :data:`TRUTH`, ``x_0 ~ N(-1, 1)``."""
    return simulate_volatility(TRUTH, steps, -1.0, 1.0, torch.Generator().manual_seed(seed)).unsqueeze(0)


def test_the_point_mass_filter_is_the_kalman_filter_on_a_linear_gaussian_model() -> None:
    a, q, r = torch.tensor([0.9, -0.5, 0.99], dtype=F64), 0.3, 0.5
    y = torch.randn(3, 200, generator=torch.Generator().manual_seed(0), dtype=F64)
    grid = torch.linspace(-20.0, 20.0, 801, dtype=F64)
    value = point_mass_log_likelihood(
        lambda g: _gaussian(g.view(1, 1, -1) - a.view(-1, 1, 1) * g.view(1, -1, 1), q),
        lambda obs, g: _gaussian(obs.unsqueeze(-1) - g, r),
        lambda g: _gaussian(g, 2.0),
        y,
        grid,
    )
    eye = torch.eye(1, dtype=F64)
    for k in range(3):
        params = LGSSMParams(a[k] * eye, q * eye, eye, r * eye, torch.zeros(1, dtype=F64), 2.0 * eye)
        exact = kalman_filter(params, y[k : k + 1].unsqueeze(-1)).log_likelihood
        torch.testing.assert_close(value[k : k + 1], exact, rtol=0, atol=1e-9)


def test_the_volatility_likelihood_is_converged_on_its_default_grid() -> None:
    raw = theta_to_unconstrained(torch.tensor([TRUTH, (-0.5, 0.8, 0.6)], dtype=F64))
    y = torch.cat([_returns(300, 0), _returns(300, 1)])
    coarse = volatility_log_likelihood(raw, y, -1.0, 1.0)
    fine = volatility_log_likelihood(raw, y, -1.0, 1.0, points=1200, bounds=(-12.0, 10.0))
    torch.testing.assert_close(coarse, fine, rtol=0, atol=1e-8)


def test_the_grid_is_checked() -> None:
    with pytest.raises(ValueError, match="equally spaced"):
        point_mass_log_likelihood(
            lambda g: g, lambda y, g: g, lambda g: g, torch.zeros(1, 2), torch.tensor([0.0, 1.0, 3.0])
        )
    with pytest.raises(ValueError, match=r"transition_log_density: expected shape \(1, 3, 3\)"):
        point_mass_log_likelihood(
            lambda g: torch.zeros(3, 3),
            lambda y, g: torch.zeros(1, 2, 3),
            lambda g: torch.zeros(3),
            torch.zeros(1, 2),
            torch.linspace(0.0, 1.0, 3),
        )
    with pytest.raises(ValueError, match=r"phi: expected values in \(-1, 1\)"):
        VolatilityDynamics(0.0, 1.0, 0.3)


def test_per_member_values_and_readback() -> None:
    dynamics = VolatilityDynamics(torch.tensor([-1.0, 0.0]), torch.tensor([0.9, 0.5]), 0.3, ensemble_size=2)
    torch.testing.assert_close(
        dynamics.theta(), torch.tensor([[-1.0, 0.9, 0.3], [0.0, 0.5, 0.3]]), rtol=1e-6, atol=1e-6
    )
    x_prev = torch.zeros(4, 3, 1)  # two streams a member
    x = torch.ones(4, 3, 1)
    pairwise = dynamics.pairwise_log_prob(x, x_prev)
    torch.testing.assert_close(pairwise.diagonal(dim1=-2, dim2=-1), dynamics.log_prob(x, x_prev))
    with pytest.raises(ValueError, match="ensemble_size=2"):
        VolatilityDynamics(torch.tensor([-1.0, 0.0]), 0.9, 0.3)


def _window_scores(estimator: str, y: torch.Tensor, members: int, particles: int, seed: int) -> torch.Tensor:
    """``(members, 3)``: each member's window gradients summed over the stream (parameters fixed)."""
    dynamics = VolatilityDynamics(*TRUTH, ensemble_size=members).double()
    prior = GaussianPrior(torch.tensor([-1.0], dtype=F64), torch.tensor([[1.0]], dtype=F64))
    pf = build_filter(
        dynamics=dynamics,
        measurement=VolatilityReturns(),
        prior=prior,
        num_particles=particles,
        ess_threshold=1.0,
    )
    loss = OnlineELBOLoss(pf, ensemble_size=members, resampling_gradient=estimator)
    generator = torch.Generator().manual_seed(seed)
    stream = y.expand(members, -1).unsqueeze(-1)
    particles_state, total = None, torch.zeros(members, 3, dtype=F64)
    for start in range(0, y.shape[1], 10):
        window = TensorDict({"observation": stream[:, start : start + 10]}, [members, 10])
        out = loss(window, particles_state, generator=generator)
        (grad,) = torch.autograd.grad(-out["loss_elbo"], [dynamics.raw])
        total, particles_state = total + grad, out["particles"]
    return total


@pytest.mark.parametrize("estimator", ["paris", "recursive"])
def test_the_carried_score_of_a_nonlinear_model_is_the_exact_score(estimator: str) -> None:
    """32 independent filters (N = 200, resampling every step) on one stream of 60 steps, windows
    of 10: the mean of their summed window gradients against autograd through the grid filter.

    The tolerance is Monte Carlo error: each coordinate's mean within 4 standard errors (the
    members' spread over sqrt(32)) plus 2% of the exact score's norm (the estimators' finite-N
    bias, O(1/N)). Measured (seeds 0-3 of the filters' draws): the largest coordinate distance was
    0.7-1.6 standard errors for ``paris`` and 1.1-2.1 for ``recursive``. The truncated estimators
    miss the score carried across windows (asserted below): ``stop_gradient``'s mean is 10.5-16.9
    standard errors off in ``phi``, ``values``' 12.5-16.1 in ``mu`` and 13.2-19.9 in ``sigma``."""
    y = _returns(60, 3)
    raw = theta_to_unconstrained(torch.tensor([TRUTH], dtype=F64)).requires_grad_(True)
    (exact,) = torch.autograd.grad(volatility_log_likelihood(raw, y, -1.0, 1.0).sum(), [raw])
    scores = _window_scores(estimator, y, members=32, particles=200, seed=0)
    mean, error = scores.mean(0), scores.std(0) / math.sqrt(scores.shape[0])
    slack = 4 * error + 0.02 * exact.norm()
    assert bool(((mean - exact[0]).abs() <= slack).all()), (mean, exact, error)


@pytest.mark.parametrize("estimator", ["stop_gradient", "values"])
def test_a_truncated_gradient_misses_the_carried_score(estimator: str) -> None:
    y = _returns(60, 3)
    raw = theta_to_unconstrained(torch.tensor([TRUTH], dtype=F64)).requires_grad_(True)
    (exact,) = torch.autograd.grad(volatility_log_likelihood(raw, y, -1.0, 1.0).sum(), [raw])
    scores = _window_scores(estimator, y, members=32, particles=200, seed=0)
    mean, error = scores.mean(0), scores.std(0) / math.sqrt(scores.shape[0])
    assert bool(((mean - exact[0]).abs() > 6 * error).any()), (mean, exact, error)
