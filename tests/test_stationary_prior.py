"""A prior that shares its parameters with the dynamics (the stationary prior of an AR(1)):
whether the first window's gradient flows through the prior's draws, against autograd of a
hand computation of the same draws (issue 37, item 5; ``docs/model-protocol.md``, the prior)."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from oldpf_td import OnlineELBOLoss, build_filter

F64 = torch.float64
B, N, R = 3, 5, 0.7  # streams, particles, the measurement's standard deviation


class AR1(nn.Module):
    """``x_t = a x_{t-1} + s e``."""

    state_dim = 1

    def __init__(self) -> None:
        super().__init__()
        self.a = nn.Parameter(torch.tensor(0.6, dtype=F64))
        self.log_s = nn.Parameter(torch.tensor(math.log(0.8), dtype=F64))

    def sample(self, x_prev: torch.Tensor) -> torch.Tensor:
        return self.a * x_prev + self.log_s.exp() * torch.randn_like(x_prev)

    def log_prob(self, x: torch.Tensor, x_prev: torch.Tensor) -> torch.Tensor:
        return _normal(x, self.a * x_prev, self.log_s.exp()).sum(-1)


class StationaryPrior(nn.Module):
    """``x_0 ~ N(0, s^2 / (1 - a^2))``, with the dynamics' own ``a`` and ``s``."""

    state_dim = 1

    def __init__(self, dynamics: AR1) -> None:
        super().__init__()
        self.dynamics = dynamics  # shared: the filter's parameters() lists a and log_s once

    def sample(self, batch_size: int, num_particles: int) -> torch.Tensor:
        a, s = self.dynamics.a, self.dynamics.log_s.exp()
        return s / torch.sqrt(1 - a**2) * torch.randn(batch_size, num_particles, 1, dtype=F64)


class Measurement(nn.Module):
    state_dim, obs_dim = 1, 1

    def log_prob(self, y: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        return _normal(y.unsqueeze(1), x, torch.tensor(R, dtype=F64)).sum(-1)


def _normal(x: torch.Tensor, mean: torch.Tensor, sd: torch.Tensor) -> torch.Tensor:
    return -0.5 * ((x - mean) / sd) ** 2 - torch.log(sd) - 0.5 * math.log(2 * math.pi)


def _filter_gradient(gradient: str) -> tuple[torch.Tensor, ...]:
    dynamics = AR1()
    pf = build_filter(
        dynamics=dynamics, measurement=Measurement(), prior=StationaryPrior(dynamics), num_particles=N
    )
    assert len(list(pf.parameters())) == 2
    y = torch.linspace(-1.0, 1.0, B, dtype=F64).reshape(B, 1, 1)
    out = OnlineELBOLoss(pf, resampling_gradient=gradient)(
        TensorDict({"observation": y}, [B, 1]), generator=torch.Generator().manual_seed(7)
    )
    return torch.autograd.grad(out["loss_elbo"], (dynamics.a, dynamics.log_s))


def _hand_gradient(through_prior: bool, pathwise: bool) -> tuple[torch.Tensor, ...]:
    """The same one-step window by hand: the prior's draw, then the dynamics', from the same seed."""
    a = torch.tensor(0.6, dtype=F64, requires_grad=True)
    log_s = torch.tensor(math.log(0.8), dtype=F64, requires_grad=True)
    g = torch.Generator().manual_seed(7)
    eps0, eps1 = torch.randn(B, N, 1, generator=g, dtype=F64), torch.randn(B, N, 1, generator=g, dtype=F64)
    s = log_s.exp()
    x0 = s / torch.sqrt(1 - a**2) * eps0
    x0 = x0 if through_prior else x0.detach()
    x1 = a * x0 + s * eps1
    y = torch.linspace(-1.0, 1.0, B, dtype=F64).reshape(B, 1, 1)
    log_w = _normal(y, x1 if pathwise else x1.detach(), torch.tensor(R, dtype=F64)).sum(-1)
    if not pathwise:  # stop_gradient: the weight carries p(x1 | x0) / stop_grad(p(x1 | x0))
        log_p = _normal(x1.detach(), a * x0, s).sum(-1)
        log_w = log_w + log_p - log_p.detach()
    loss = -(torch.logsumexp(log_w, -1) - math.log(N)).mean()
    return torch.autograd.grad(loss, (a, log_s))


def test_the_first_windows_gradient_flows_through_the_stationary_priors_draws() -> None:
    filtered = _filter_gradient("values")
    torch.testing.assert_close(filtered, _hand_gradient(through_prior=True, pathwise=True))
    without_prior = _hand_gradient(through_prior=False, pathwise=True)
    assert all((f - w).abs() > 1e-3 for f, w in zip(filtered, without_prior, strict=True))


@pytest.mark.parametrize("gradient", ["stop_gradient", "marginal"])
def test_the_fisher_gradients_take_the_priors_draws_as_constants(gradient) -> None:
    # One step from the prior: the marginal mode has no cloud yet and equals stop_gradient.
    reference = _hand_gradient(through_prior=False, pathwise=False)
    torch.testing.assert_close(_filter_gradient(gradient), reference)
    leaking = _hand_gradient(through_prior=True, pathwise=False)
    assert any((r - w).abs() > 1e-3 for r, w in zip(reference, leaking, strict=True))
