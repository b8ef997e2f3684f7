"""Tests of the learned linear Gaussian form and its locally optimal proposal."""

from __future__ import annotations

import math
from types import SimpleNamespace

import pytest
import torch
from omegaconf import OmegaConf
from tensordict import TensorDict
from torch.distributions import MultivariateNormal

from oldpf_td.data.kalman import kalman_filter
from oldpf_td.experiments.filters_from_config import frozen_components, make_filter
from oldpf_td.experiments.registry import make_data
from oldpf_td.modules.filter import build_filter
from oldpf_td.modules.flows import realnvp
from oldpf_td.modules.learned_linear_gaussian import LinearGaussianProposal, learned_linear_gaussian
from oldpf_td.modules.linear_gaussian import LGSSMParams
from oldpf_td.modules.priors import GaussianPrior

F64 = torch.float64


def _double_models(params: LGSSMParams, ensemble_size: int | None = None, learn_noise: bool = False):
    dynamics, measurement = learned_linear_gaussian(params, ensemble_size, learn_noise)
    return dynamics.double(), measurement.double()


def _predictive_log_prob(params: LGSSMParams, x_prev: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """``log p(y_t | x_{t-1}) = log N(y; C A x_prev, C Q C^T + R)`` per particle, in closed form."""
    a, c = params.transition, params.emission
    mean = x_prev @ a.T @ c.T
    cov = c @ params.transition_cov @ c.T + params.emission_cov
    return MultivariateNormal(mean, cov).log_prob(y.unsqueeze(-2).expand_as(mean))


def _member(params: LGSSMParams, dynamics, measurement, k: int) -> LGSSMParams:
    """Member ``k``'s model as plain parameters."""
    return LGSSMParams(
        transition=dynamics.mean_map.layer.weight[k].detach(),
        transition_cov=params.transition_cov,
        emission=measurement.mean_map.layer.weight[k].detach(),
        emission_cov=params.emission_cov,
        initial_mean=params.initial_mean,
        initial_cov=params.initial_cov,
    )


def test_incremental_weight_is_the_predictive_likelihood_at_any_particle(lgssm) -> None:
    # p(x | x_prev) p(y | x) = p(y | x_prev) q(x | x_prev, y) holds for every x iff q is
    # the exact posterior: the weight must not depend on the particle drawn.
    params = lgssm(3, 2)
    dynamics, measurement = _double_models(params)
    proposal = LinearGaussianProposal(dynamics, measurement)
    gen = torch.Generator().manual_seed(0)
    x_prev = torch.randn(4, 6, 3, generator=gen, dtype=F64)
    y = torch.randn(4, 2, generator=gen, dtype=F64)
    expected = _predictive_log_prob(params, x_prev, y)
    x, log_q = proposal.sample(x_prev, y)
    torch.testing.assert_close(proposal.log_prob(x, x_prev, y), log_q, rtol=1e-12, atol=1e-12)
    anywhere = 3.0 * torch.randn(x.shape, generator=gen, dtype=F64)
    for particles, log_proposal in ((x, log_q), (anywhere, proposal.log_prob(anywhere, x_prev, y))):
        weight = dynamics.log_prob(particles, x_prev) + measurement.log_prob(y, particles) - log_proposal
        torch.testing.assert_close(weight, expected, rtol=1e-10, atol=1e-10)


def test_gradient_of_the_weight_is_the_gradient_of_the_predictive_likelihood(lgssm) -> None:
    # The identity holds pathwise for the reparameterised draw, so the gradients with
    # respect to A and C (and the learned noise scales) agree with the closed form's.
    params = lgssm(3, 2)
    dynamics, measurement = _double_models(params, learn_noise=True)
    proposal = LinearGaussianProposal(dynamics, measurement)
    gen = torch.Generator().manual_seed(1)
    x_prev = torch.randn(2, 5, 3, generator=gen, dtype=F64)
    y = torch.randn(2, 2, generator=gen, dtype=F64)
    x, log_q = proposal.sample(x_prev, y)
    weight = dynamics.log_prob(x, x_prev) + measurement.log_prob(y, x) - log_q
    learned = [*dynamics.parameters(), *measurement.parameters()]
    learned = [p for p in learned if p.requires_grad]
    got = torch.autograd.grad(weight.sum(), learned, allow_unused=True)

    a, c = dynamics.mean_map.layer.weight, measurement.mean_map.layer.weight
    q = dynamics.noise.member_log_scale()[0].exp()
    r = measurement.noise.member_log_scale()[0].exp()
    closed = LGSSMParams(a, torch.diag(q**2), c, torch.diag(r**2), params.initial_mean, params.initial_cov)
    expected = torch.autograd.grad(_predictive_log_prob(closed, x_prev, y).sum(), learned, allow_unused=True)
    for g, e in zip(got, expected):
        assert g is not None and e is not None
        torch.testing.assert_close(g, e, rtol=1e-9, atol=1e-9)


def test_samples_have_the_kalman_update_moments(lgssm) -> None:
    params = lgssm(3, 2)
    dynamics, measurement = _double_models(params)
    proposal = LinearGaussianProposal(dynamics, measurement)
    x_prev = torch.tensor([[[0.5, -1.0, 2.0]]], dtype=F64)
    y = torch.tensor([[1.5, -0.5]], dtype=F64)
    n = 200_000
    torch.manual_seed(2)
    x, _ = proposal.sample(x_prev.expand(1, n, 3), y)
    a, c, q, r = params.transition, params.emission, params.transition_cov, params.emission_cov
    prior_mean = a @ x_prev[0, 0]
    gain = q @ c.T @ torch.linalg.inv(c @ q @ c.T + r)
    mean = prior_mean + gain @ (y[0] - c @ prior_mean)
    cov = q - gain @ c @ q
    samples = x[0]
    # Sample mean and covariance: each entry within 5 standard errors (Gaussian moments).
    mean_se = (cov.diagonal() / n).sqrt()
    assert bool(((samples.mean(0) - mean).abs() < 5 * mean_se).all())
    cov_se = ((cov.diagonal()[:, None] * cov.diagonal()[None, :] + cov**2) / n).sqrt()
    assert bool(((torch.cov(samples.T) - cov).abs() < 5 * cov_se).all())


def test_ensemble_members_match_stand_alone_models(lgssm, perturb) -> None:
    params = lgssm(3, 2)
    members = 3
    dynamics, measurement = _double_models(params, ensemble_size=members)
    gen = torch.Generator().manual_seed(3)
    perturb(dynamics, 0.1, gen)
    perturb(measurement, 0.3, gen)
    proposal = LinearGaussianProposal(dynamics, measurement)
    x_prev = torch.randn(2 * members, 4, 3, generator=gen, dtype=F64)
    y = torch.randn(2 * members, 2, generator=gen, dtype=F64)
    x = torch.randn(x_prev.shape, generator=gen, dtype=F64)
    together = proposal.log_prob(x, x_prev, y)
    for k in range(members):
        rows = slice(2 * k, 2 * k + 2)
        alone = LinearGaussianProposal(*_double_models(_member(params, dynamics, measurement, k)))
        torch.testing.assert_close(together[rows], alone.log_prob(x[rows], x_prev[rows], y[rows]))
        member = _member(params, dynamics, measurement, k)
        weight = dynamics.log_prob(x, x_prev) + measurement.log_prob(y, x) - together
        torch.testing.assert_close(weight[rows], _predictive_log_prob(member, x_prev[rows], y[rows]))


def test_filter_with_the_optimal_proposal_matches_the_kalman_filter(lgssm, observations) -> None:
    params = lgssm(3, 2)
    y = observations(params, 15)
    y[0, 6] = float("nan")  # a missing measurement: both filters only predict there
    kf = kalman_filter(params, y)
    dynamics, measurement = _double_models(params)
    pf = build_filter(
        dynamics=dynamics,
        measurement=measurement,
        proposal=LinearGaussianProposal(dynamics, measurement),
        prior=GaussianPrior(params.initial_mean, params.initial_cov),
        num_particles=2000,
    ).double()
    copies = 8
    torch.manual_seed(4)
    window = TensorDict({"observation": y.expand(copies, -1, -1).clone()}, [copies, 15])
    with torch.no_grad():
        outputs, _ = pf.filter(window)
    # One run's error is about sqrt(P / ESS): with the ESS above 0.2 N at every step, at most
    # 0.05 of the posterior standard deviation; the mean of 8 runs at most 0.02, so 0.1 is
    # 5 of those (a proposal ignoring y, or a wrong gain, is off by a good part of one).
    standardised = (outputs["estimate"].mean(0) - kf.means[0]) / kf.covs[0].diagonal(dim1=-2, dim2=-1).sqrt()
    assert float(standardised.abs().max()) < 0.1
    assert float(outputs["ess"].min()) > 0.2 * 2000
    # log p(y_t | y_{1:t-1}): the mean over runs of the estimated increments is close to exact.
    increments = outputs["log_evidence"].mean(0)
    torch.testing.assert_close(increments, kf.log_likelihood_increments[0], rtol=0, atol=0.02)


def test_a_flow_model_is_refused(lgssm) -> None:
    params = lgssm(2, 2)
    dynamics, measurement = _double_models(params)
    dynamics.flow = realnvp(2)
    with pytest.raises(ValueError, match="dynamics: expected a linear map with diagonal Gaussian noise"):
        LinearGaussianProposal(dynamics, measurement)


def test_a_full_covariance_is_refused() -> None:
    params = LGSSMParams(
        torch.eye(2),
        torch.tensor([[1.0, 0.5], [0.5, 1.0]]),
        torch.eye(2),
        torch.eye(2),
        torch.zeros(2),
        torch.eye(2),
    )
    with pytest.raises(ValueError, match="transition_cov: expected a diagonal covariance"):
        learned_linear_gaussian(params)


def _filter_config(**overrides):
    cfg = OmegaConf.load("configs/filter/nf.yaml")
    cfg.update(overrides)
    return cfg


def test_make_filter_builds_the_known_lgssm_form_per_member() -> None:
    data = make_data(SimpleNamespace(name="lgssm", d=2, variant="paper"), [0, 1], 20, 4, 5)
    pf = make_filter(data, _filter_config(dynamics="known", measurement="known"), 16)
    propose, likelihood = pf.step.module["propose"], pf.step.module["likelihood"]
    assert isinstance(propose.proposal, LinearGaussianProposal)
    emission = likelihood.measurement.mean_map.layer.weight
    # Started at the pre-training model (theta2 = 0.5 I in the paper variant), one copy per seed.
    torch.testing.assert_close(emission, 0.5 * torch.eye(2).expand(2, 2, 2))
    learned = {name for name, p in pf.named_parameters() if p.requires_grad}
    assert learned == {
        "step.module.propose.dynamics.mean_map.layer.weight",
        "step.module.likelihood.measurement.mean_map.layer.weight",
    }
    with frozen_components(pf, ["dynamics", "measurement"]):  # "proposal" owns nothing to freeze
        assert all(p.requires_grad for p in (emission, propose.dynamics.mean_map.layer.weight))
    outputs, _ = pf.filter(data.stream[:, :5])
    assert bool(torch.isfinite(outputs["log_evidence"]).all())
    assert math.isfinite(float(outputs["ess"].detach().mean()))


def test_make_filter_refuses_half_the_known_lgssm_form() -> None:
    data = make_data(SimpleNamespace(name="lgssm", d=2, variant="paper"), [0], 20, 4, 5)
    with pytest.raises(ValueError, match=r"filter\.dynamics=known and filter\.measurement=known go together"):
        make_filter(data, _filter_config(dynamics="flow", measurement="known"), 16)
