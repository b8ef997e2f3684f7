"""A user's own model at the filter's boundary: its output shapes, the densities a gradient
needs, the orientation of ``pairwise_log_prob``, and the generator of a learning run
(issue 37, items 2, 3, 4 and 8)."""

from __future__ import annotations

import copy
import math
import warnings

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from oldpf_td import OnlineELBOLoss, OnlineLearner, build_filter, resampling_gradient_mode
from oldpf_td.modules import components
from oldpf_td.modules.linear_gaussian import (
    identity_measurement,
    linear_gaussian_dynamics,
    random_walk_dynamics,
)
from oldpf_td.modules.priors import GaussianPrior

F64 = torch.float64


class AR1(nn.Module):
    """``x_t = a x_{t-1} + s e``: a user's dynamics, its ``pairwise_log_prob`` in either orientation."""

    state_dim = 1

    def __init__(
        self, a: float = 0.8, s: float = 0.5, transposed: bool = False, log_prob: bool = True
    ) -> None:
        super().__init__()
        self.a = nn.Parameter(torch.tensor(a, dtype=F64))
        self.log_s = nn.Parameter(torch.tensor(math.log(s), dtype=F64))
        self.transposed = transposed
        if not log_prob:
            self.log_prob = None  # a dynamics that only samples

    def sample(self, x_prev: torch.Tensor) -> torch.Tensor:
        return self.a * x_prev + self.log_s.exp() * torch.randn_like(x_prev)

    def log_prob(self, x: torch.Tensor, x_prev: torch.Tensor) -> torch.Tensor:
        s = self.log_s.exp()
        z = (x - self.a * x_prev) / s
        return (-0.5 * z**2 - torch.log(s) - 0.5 * math.log(2 * math.pi)).sum(-1)

    def pairwise_log_prob(self, x: torch.Tensor, x_prev: torch.Tensor) -> torch.Tensor:
        pairs = self.log_prob(x.unsqueeze(2), x_prev.unsqueeze(1))  # [b, i, j] = p(x_i | x_prev_j)
        return pairs.transpose(1, 2) if self.transposed else pairs


class NoPairwise(AR1):
    pairwise_log_prob = None


class ColumnMeasurement(nn.Module):
    """A measurement returning ``(B, N, 1)``, the mistake of issue 37's item 4."""

    state_dim, obs_dim = 1, 1

    def log_prob(self, y: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        return -0.5 * (y.unsqueeze(1) - x) ** 2


def _filter(dynamics: nn.Module, measurement: nn.Module | None = None, n: int = 8, **kwargs):
    prior = GaussianPrior(torch.zeros(1, dtype=F64), torch.eye(1, dtype=F64))
    return build_filter(
        dynamics=dynamics,
        measurement=measurement or identity_measurement(1).double(),
        prior=prior,
        num_particles=n,
        **kwargs,
    )


def _window(b: int = 2, length: int = 5, seed: int = 0) -> TensorDict:
    y = torch.randn(b, length, 1, generator=torch.Generator().manual_seed(seed), dtype=F64)
    return TensorDict({"observation": y}, [b, length])


@pytest.mark.parametrize("fused", [None, False])
def test_a_measurement_of_the_wrong_shape_is_named_with_the_shape_expected(fused) -> None:
    pf = _filter(AR1(), ColumnMeasurement(), n=4, fused=fused)
    with pytest.raises(
        ValueError,
        match=r"ColumnMeasurement\.log_prob\(y, x\): expected shape \(2, 4\) \(B, N\), got \(2, 4, 1\)",
    ):
        pf.filter(_window())


class WideDynamics(AR1):
    def sample(self, x_prev: torch.Tensor) -> torch.Tensor:
        return super().sample(x_prev).expand(*x_prev.shape[:2], 2)

    def log_prob(self, x: torch.Tensor, x_prev: torch.Tensor) -> torch.Tensor:
        return super().log_prob(x, x_prev).unsqueeze(-1)


def test_dynamics_and_prior_outputs_are_checked_by_name() -> None:
    with pytest.raises(ValueError, match=r"WideDynamics\.sample\(x_prev\): expected shape \(2, 4, 1\)"):
        _filter(WideDynamics(), n=4).filter(_window())
    narrow = AR1()
    narrow.log_prob = lambda x, x_prev: AR1.log_prob(narrow, x, x_prev).unsqueeze(-1)
    with (
        resampling_gradient_mode("stop_gradient"),
        pytest.raises(
            ValueError, match=r"AR1\.log_prob\(x, x_prev\): expected shape \(2, 4\) \(B, N\), got \(2, 4, 1\)"
        ),
    ):
        _filter(narrow, n=4).filter(_window())

    class FlatPrior(GaussianPrior):
        def sample(self, batch_size: int, num_particles: int) -> torch.Tensor:
            return super().sample(batch_size, num_particles)[..., 0]

    pf = _filter(AR1(), n=4)
    pf.prior = FlatPrior(torch.zeros(1, dtype=F64), torch.eye(1, dtype=F64))
    with pytest.raises(
        ValueError, match=r"FlatPrior\.sample\(batch_size, num_particles\): expected shape \(2, 4, 1\)"
    ):
        pf.filter(_window())


@pytest.mark.parametrize("gradient", ["stop_gradient", "marginal"])
def test_a_bootstrap_gradient_that_needs_the_transition_density_is_refused_at_construction(gradient) -> None:
    pf = _filter(AR1(log_prob=False))
    with pytest.raises(
        TypeError, match=f"dynamics AR1 has no log_prob method, which resampling_gradient='{gradient}'"
    ):
        OnlineELBOLoss(pf, resampling_gradient=gradient)
    OnlineELBOLoss(pf, resampling_gradient="values")(_window())  # the paper's gradient needs none
    with resampling_gradient_mode(gradient), pytest.raises(TypeError, match="dynamics AR1 has no log_prob"):
        pf.filter(_window())  # the mode set by hand: the same message, at the first step


def test_a_proposal_filter_needs_the_transition_density_at_construction() -> None:
    class Proposal(nn.Module):
        def sample(self, x_prev, y):
            return x_prev, torch.zeros(x_prev.shape[:2], dtype=x_prev.dtype)

    with pytest.raises(
        TypeError, match="dynamics AR1 has no log_prob method, which a filter with a proposal"
    ):
        _filter(AR1(log_prob=False), proposal=Proposal())


def _marginal_gradient(dynamics: nn.Module) -> torch.Tensor:
    pf = _filter(dynamics, n=6)
    loss = OnlineELBOLoss(pf, resampling_gradient="marginal")(
        _window(), generator=torch.Generator().manual_seed(1)
    )
    return torch.autograd.grad(loss["loss_elbo"], dynamics.log_s)[0]


def test_a_transposed_pairwise_log_prob_is_named_and_a_missing_one_warns_once() -> None:
    with pytest.raises(ValueError, match=r"AR1\.pairwise_log_prob\(x, x_prev\) looks transposed"):
        _marginal_gradient(AR1(transposed=True))
    components._FALLBACK_WARNED.discard(NoPairwise)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        fallback = _marginal_gradient(NoPairwise())
        _marginal_gradient(NoPairwise())
    fallbacks = [w for w in caught if "has no pairwise_log_prob" in str(w.message)]
    assert len(fallbacks) == 1 and "NoPairwise" in str(fallbacks[0].message)
    # The right orientation gives the broadcast log_prob's gradient (an independent reference).
    torch.testing.assert_close(_marginal_gradient(AR1()), fallback)


def test_the_orientation_check_compares_off_diagonal_pairs() -> None:
    dynamics = linear_gaussian_dynamics(2.0 * torch.eye(1), torch.eye(1))
    x, x_prev = torch.randn(1, 3, 1), torch.randn(1, 3, 1)
    components.check_pairwise_orientation(dynamics, x, x_prev)
    dynamics.pairwise_log_prob = lambda a, b: type(dynamics).pairwise_log_prob(dynamics, a, b).transpose(1, 2)
    with pytest.raises(ValueError, match="looks transposed"):
        components.check_pairwise_orientation(dynamics, x, x_prev)


def test_the_elbo_loss_draws_from_its_generator() -> None:
    pf = _filter(random_walk_dynamics(1).double())
    loss = OnlineELBOLoss(pf)

    def run(seed: int) -> tuple[torch.Tensor, torch.Tensor]:
        out = loss(_window(), generator=torch.Generator().manual_seed(seed))
        return out["loss_elbo"].detach(), out["particles", "x"]

    state = torch.get_rng_state()
    (a, xa), (b, xb), (c, _) = run(3), run(3), run(4)
    assert torch.equal(a, b) and torch.equal(xa, xb) and not torch.equal(a, c)
    assert torch.equal(torch.get_rng_state(), state)  # the default generator was not used


def _learn(seed: int, pf: nn.Module, stream: TensorDict) -> tuple[torch.Tensor, list[torch.Tensor]]:
    pf = copy.deepcopy(pf)
    learner = OnlineLearner(pf, "ol_dpf", torch.optim.Adam(pf.parameters(), lr=0.05), window_length=4)
    result = learner.run(stream, generator=torch.Generator().manual_seed(seed))
    return result.evidence, [p.detach().clone() for p in pf.parameters()]


def test_two_learning_runs_with_equally_seeded_generators_are_identical() -> None:
    pf, stream = _filter(AR1()), _window(b=2, length=12)
    (ev_a, p_a), (ev_b, p_b), (ev_c, p_c) = (
        _learn(0, pf, stream),
        _learn(0, pf, stream),
        _learn(1, pf, stream),
    )
    assert torch.equal(ev_a, ev_b) and all(torch.equal(x, y) for x, y in zip(p_a, p_b, strict=True))
    assert not torch.equal(ev_a, ev_c) and not all(torch.equal(x, y) for x, y in zip(p_a, p_c, strict=True))
    assert not all(
        torch.equal(x, y.detach()) for x, y in zip(p_a, pf.parameters(), strict=True)
    )  # it learned
