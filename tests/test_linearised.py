"""The linearised (EKF) proposal against exact references: the exact optimal proposal of a
linear model, the covariance form of the Kalman update with an autograd Jacobian, and the
one-step evidence of a nonlinear model by quadrature."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from oldpf_td.data.lgssm import lgssm_params
from oldpf_td.experiments.tasks.tracking.models import TrackingMeasurement
from oldpf_td.experiments.tasks.tracking.simulator import TrackingParams
from oldpf_td.modules.dynamics import FlowDynamics
from oldpf_td.modules.filter import build_filter
from oldpf_td.modules.flows import realnvp
from oldpf_td.modules.learned_linear_gaussian import LinearGaussianProposal, learned_linear_gaussian
from oldpf_td.modules.linearised import LinearisedGaussianProposal
from oldpf_td.modules.maps import LinearMap
from oldpf_td.modules.measurement import GaussianMeasurement
from oldpf_td.modules.noise import DiagonalGaussianNoise
from oldpf_td.modules.priors import GaussianPrior


@pytest.mark.parametrize("ensemble_size", [None, 2])
def test_equals_the_exact_optimal_proposal_of_a_linear_model(ensemble_size):
    torch.manual_seed(0)
    dynamics, measurement = learned_linear_gaussian(lgssm_params(3), ensemble_size=ensemble_size)
    with torch.no_grad():  # members differ, so a row read with another member's matrices would show
        for parameter in (*dynamics.parameters(), *measurement.parameters()):
            parameter.add_(0.3 * torch.randn_like(parameter))
    exact = LinearGaussianProposal(dynamics, measurement)
    linearised = LinearisedGaussianProposal(dynamics, measurement)
    x_prev, y, x = torch.randn(4, 6, 3), torch.randn(4, 3), torch.randn(4, 6, 3)
    # log q is of order 100 at these draws: float32 rounding, relative.
    expected = exact.log_prob(x, x_prev, y)
    torch.testing.assert_close(linearised.log_prob(x, x_prev, y), expected, atol=1e-4, rtol=1e-5)


class _Range(nn.Module):
    """A range sensor ``h(x) = |x - s|`` with Gaussian noise ``r``, as a user would write it."""

    obs_dim, state_dim = 1, 2

    def __init__(self, sensor: torch.Tensor, std: float) -> None:
        super().__init__()
        self.sensor, self.noise_std = sensor, std

    def predict(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.sensor).norm(dim=-1, keepdim=True)

    def log_prob(self, y: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        residual = (y.unsqueeze(-2) - self.predict(x)).squeeze(-1) / self.noise_std
        return -0.5 * residual**2 - math.log(self.noise_std) - 0.5 * math.log(2 * math.pi)


TRANSITION = torch.tensor([[0.9, 0.2], [-0.1, 0.8]])


def _moving_dynamics(scale: torch.Tensor) -> FlowDynamics:
    transition = TRANSITION
    return FlowDynamics(2, LinearMap(2, 2, transition), DiagonalGaussianNoise(2, scale, learnable=False))


def test_moments_are_the_extended_kalman_update():
    """Covariance form ``P = Q - Q H^T (H Q H^T + R)^{-1} H Q`` with the Jacobian of
    ``torch.autograd.functional.jacobian``, against the proposal's information form."""
    torch.manual_seed(1)
    q, r = torch.tensor([0.7, 0.4]), 0.3
    dynamics, sensor = _moving_dynamics(q), _Range(torch.tensor([1.0, -0.5]), r)
    proposal = LinearisedGaussianProposal(dynamics, sensor)
    x_prev, y = torch.randn(1, 3, 2), torch.tensor([[1.7]])
    mean, cholesky = proposal._moments(x_prev, y)
    for i in range(3):
        mu = dynamics.mean_map(x_prev[0, i])
        jac = torch.autograd.functional.jacobian(sensor.predict, mu)  # (1, 2)
        cov_q, cov_r = torch.diag(q**2), torch.tensor([[r**2]])
        gain = cov_q @ jac.T @ torch.linalg.inv(jac @ cov_q @ jac.T + cov_r)
        expected_mean = mu + (gain @ (y[0] - sensor.predict(mu))).squeeze(-1)
        expected_cov = cov_q - gain @ jac @ cov_q
        torch.testing.assert_close(mean[0, i], expected_mean, atol=1e-5, rtol=0)
        precision = cholesky[0, i] @ cholesky[0, i].T
        torch.testing.assert_close(torch.linalg.inv(precision), expected_cov, atol=1e-5, rtol=0)


def test_draws_have_the_stated_density_and_moments():
    torch.manual_seed(2)
    dynamics, sensor = _moving_dynamics(torch.tensor([0.7, 0.4])), _Range(torch.tensor([1.0, -0.5]), 0.3)
    proposal = LinearisedGaussianProposal(dynamics, sensor)
    x_prev, y = torch.full((1, 20000, 2), 0.5), torch.tensor([[1.7]])
    x, log_q = proposal.sample(x_prev, y)
    torch.testing.assert_close(log_q, proposal.log_prob(x, x_prev, y), atol=1e-4, rtol=0)
    mean, cholesky = proposal._moments(x_prev[:, :1], y)
    cov = torch.linalg.inv(cholesky[0, 0] @ cholesky[0, 0].T)
    # 20,000 draws: the sample mean's standard error is below 0.005 a coordinate (std < 0.7).
    torch.testing.assert_close(x[0].mean(0), mean[0, 0], atol=0.02, rtol=0)
    torch.testing.assert_close(torch.cov(x[0].T), cov, atol=0.02, rtol=0)


def _one_step_log_evidence(proposal: bool, dynamics, sensor, y: float) -> torch.Tensor:
    pf = build_filter(
        dynamics=dynamics,
        measurement=sensor,
        proposal=LinearisedGaussianProposal(dynamics, sensor) if proposal else None,
        prior=GaussianPrior(torch.zeros(2), torch.eye(2)),
        num_particles=2000,
    )
    outputs, _ = pf.filter(TensorDict({"observation": torch.full((16, 1, 1), y)}, [16, 1]))
    return outputs.get("log_evidence")[:, 0]


def _quadrature_log_evidence(cov: torch.Tensor, sensor: _Range, y: float) -> float:
    """``log E[N(y; h(x_1), r^2)]``, ``x_1 ~ N(0, cov)``, on a 601 x 601 grid over +-6 std."""
    grid = torch.linspace(-6, 6, 601, dtype=torch.float64)
    u = torch.stack(torch.meshgrid(grid, grid, indexing="ij"), -1).reshape(-1, 2)
    points = u @ torch.linalg.cholesky(cov.double()).T
    log_weight = -0.5 * (u**2).sum(-1) - math.log(2 * math.pi) + 2 * math.log(12 / 600)
    log_like = sensor.log_prob(torch.tensor([[y]], dtype=torch.float64), points.unsqueeze(0))[0]
    return torch.logsumexp(log_weight + log_like, 0).item()


def test_one_step_evidence_matches_quadrature():
    """One nonlinear observation: the filter's log-evidence with the linearised proposal is
    unbiased for ``log p(y_1)`` (a grid), and less variable than the bootstrap filter's."""
    torch.manual_seed(3)
    q = torch.tensor([0.7, 0.4])
    dynamics, sensor = _moving_dynamics(q), _Range(torch.tensor([4.0, -3.0]), 0.3)
    exact = _quadrature_log_evidence(TRANSITION @ TRANSITION.T + torch.diag(q**2), sensor, 5.2)
    linearised = _one_step_log_evidence(True, dynamics, sensor, 5.2)
    bootstrap = _one_step_log_evidence(False, dynamics, sensor, 5.2)
    # Sixteen estimates at N = 2,000 spread by 0.011-0.017 (the bootstrap's by 0.018-0.037; seeds
    # 0-7): their mean's standard error is about 0.0035 (3.4 of them allowed), and the bias of
    # the log of an unbiased estimate is O(1/N). The ratio of spreads was 0.37-0.67.
    assert abs(linearised.double().mean().item() - exact) < 0.012
    assert linearised.std().item() < 0.85 * bootstrap.std().item()


def test_tracking_sensor_needs_no_extra_arguments():
    measurement = TrackingMeasurement(TrackingParams())
    dynamics = FlowDynamics(5, nn.Identity(), DiagonalGaussianNoise(5, torch.ones(5), learnable=False))
    proposal = LinearisedGaussianProposal(dynamics, measurement)
    x_prev = torch.tensor([[[30.0, 10.0, 1.0, 0.0, 0.0]]]).expand(1, 4, 5)
    x, log_q = proposal.sample(x_prev, measurement.predict(x_prev[:, :1, :] + 2.0)[:, 0])
    assert x.shape == (1, 4, 5) and bool(torch.isfinite(log_q).all())


def test_refuses_what_it_cannot_linearise():
    noise = DiagonalGaussianNoise(2)
    with_flow = FlowDynamics(2, LinearMap(2, 2), noise, realnvp(2))
    sensor = GaussianMeasurement(2, 2, LinearMap(2, 2), DiagonalGaussianNoise(2))
    with pytest.raises(TypeError, match="Gaussian transition"):
        LinearisedGaussianProposal(with_flow, sensor)
    plain = FlowDynamics(2, LinearMap(2, 2), noise)
    with pytest.raises(ValueError, match="observation_std"):
        LinearisedGaussianProposal(plain, sensor, observation_std=-1.0)
    with pytest.raises(TypeError, match="observation_std"):
        LinearisedGaussianProposal(plain, _Range.__new__(_Range))
