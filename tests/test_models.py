"""Tests of the model components: noise, priors, maps, known models, and NF-DPF gradients."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torch.distributions import MultivariateNormal, Normal

from oldpf_td.modules.filter import build_filter
from oldpf_td.modules.linear_gaussian import known_linear_gaussian
from oldpf_td.modules.maps import FixedAffine, LinearMap, ResidualMLP
from oldpf_td.modules.nfdpf import flow_measurement, nf_dpf
from oldpf_td.modules.noise import DiagonalGaussianNoise, FullGaussianNoise
from oldpf_td.modules.priors import GaussianPrior, UniformBoxPrior

pytestmark = pytest.mark.usefixtures("single_thread")

F64 = torch.float64
DRAWS = 200_000  # samples for the moment checks


@pytest.fixture(autouse=True)
def _seed() -> None:
    torch.manual_seed(0)


def _assert_mean_cov(samples: torch.Tensor, mean: torch.Tensor, cov: torch.Tensor) -> None:
    """Sample mean and covariance of ``samples`` ``(n, d)`` within 5 standard errors.

    For Gaussian samples ``se(mean_i) = sqrt(cov_ii / n)`` and
    ``se(cov_ij) = sqrt((cov_ii cov_jj + cov_ij**2) / n)``.
    """
    n = samples.shape[0]
    diag = cov.diagonal()
    assert torch.all((samples.mean(0) - mean).abs() <= 5 * (diag / n).sqrt())
    se_cov = ((diag[:, None] * diag[None, :] + cov.square()) / n).sqrt()
    assert torch.all((torch.cov(samples.T) - cov).abs() <= 5 * se_cov)


# --------------------------------------------------------------------------- noise


def test_diagonal_noise_log_prob_is_normal() -> None:
    scale = torch.tensor([0.3, 1.0, 2.5], dtype=F64)
    noise = DiagonalGaussianNoise(3, scale=scale).double()
    torch.testing.assert_close(noise.scale(torch.zeros(1, 3, dtype=F64)), scale, rtol=1e-6, atol=0)
    residual = 3 * torch.randn(4, 7, 3, dtype=F64)
    expected = Normal(torch.zeros(3, dtype=F64), noise.scale(residual)).log_prob(residual).sum(-1)
    torch.testing.assert_close(noise.log_prob(residual), expected, rtol=1e-12, atol=1e-12)
    samples = noise.sample(torch.zeros(DRAWS, 3, dtype=F64))
    _assert_mean_cov(samples, torch.zeros(3, dtype=F64), torch.diag(noise.scale(samples).square()))


@pytest.mark.parametrize("raw", [1e6, -1e6, 1e30, -1e30])
def test_diagonal_noise_scale_stays_bounded(raw: float) -> None:
    noise = DiagonalGaussianNoise(
        2, scale=0.5, min_log_scale=-4.0, max_log_scale=2.0, parameterisation="bounded"
    )
    with torch.no_grad():
        noise.raw.fill_(raw)
    scale = noise.scale(torch.zeros(1, 2))
    assert bool(((scale >= math.exp(-4.0) * (1 - 1e-6)) & (scale <= math.exp(2.0) * (1 + 1e-6))).all())
    log_p = noise.log_prob(torch.randn(5, 2))
    assert bool(torch.isfinite(log_p).all())
    log_p.sum().backward()
    assert bool(torch.isfinite(noise.raw.grad).all())


def test_diagonal_noise_rejects_an_initial_scale_outside_the_bounds() -> None:
    bounds = {"min_log_scale": -7.0, "max_log_scale": 5.0, "parameterisation": "bounded"}
    with pytest.raises(ValueError, match="outside the allowed range"):
        DiagonalGaussianNoise(2, scale=1e-4, **bounds)  # log 1e-4 = -9.2 < -7
    with pytest.raises(ValueError, match="outside the allowed range"):
        DiagonalGaussianNoise(2, scale=1e3, **bounds)  # log 1e3 = 6.9 > 5
    noise = DiagonalGaussianNoise(1, scale=1e-3, **bounds)  # log 1e-3 = -6.9: inside
    with torch.no_grad():
        noise.raw.fill_(-1e9)
    torch.testing.assert_close(noise.scale(torch.zeros(1, 1)), torch.tensor([math.exp(-7.0)]))


def test_diagonal_noise_ensemble_members_have_their_own_scale() -> None:
    noise = DiagonalGaussianNoise(2, scale=1.0, ensemble_size=2)
    with torch.no_grad():
        noise.raw[1] += 1.0
    scale = noise.scale(torch.zeros(4, 3, 2))  # rows 0, 1: member 0; rows 2, 3: member 1
    assert scale.shape == (4, 1, 2)
    torch.testing.assert_close(scale[0], scale[1])
    assert bool((scale[2] > scale[0]).all())
    torch.testing.assert_close(scale[0, 0], torch.ones(2))


def test_full_noise_is_multivariate_normal() -> None:
    m = torch.tensor([[1.0, 0.6, -0.3], [0.0, 0.8, 0.2], [0.0, 0.0, 0.5]], dtype=F64)
    cov = m @ m.T
    noise = FullGaussianNoise(cov)
    residual = torch.randn(4, 6, 3, dtype=F64)
    expected = MultivariateNormal(torch.zeros(3, dtype=F64), cov).log_prob(residual)
    torch.testing.assert_close(noise.log_prob(residual), expected, rtol=1e-12, atol=1e-12)
    _assert_mean_cov(noise.sample(torch.zeros(DRAWS, 3, dtype=F64)), torch.zeros(3, dtype=F64), cov)
    with pytest.raises(ValueError, match="square"):
        FullGaussianNoise(torch.ones(2, 3))


# --------------------------------------------------------------------------- priors


def test_gaussian_prior_moments() -> None:
    mean = torch.tensor([1.0, -2.0], dtype=F64)
    cov = torch.tensor([[2.0, 0.6], [0.6, 0.5]], dtype=F64)
    prior = GaussianPrior(mean, cov)
    samples = prior.sample(4, DRAWS // 4)
    assert samples.shape == (4, DRAWS // 4, 2) and samples.dtype == F64
    _assert_mean_cov(samples.reshape(-1, 2), mean, cov)
    with pytest.raises(ValueError, match="expected"):
        GaussianPrior(mean, torch.eye(3, dtype=F64))


def test_uniform_box_prior_bounds_and_moments() -> None:
    low = torch.tensor([-1.0, 2.0, 5.0], dtype=F64)
    high = torch.tensor([3.0, 2.5, 5.0], dtype=F64)  # the last dimension is a point
    samples = UniformBoxPrior(low, high).sample(2, DRAWS // 2)
    assert samples.shape == (2, DRAWS // 2, 3) and samples.dtype == F64
    flat = samples.reshape(-1, 3)
    assert bool(((flat >= low) & (flat <= high)).all())
    width = high - low
    # Uniform: var = w^2 / 12, and the sample variance has variance (mu4 - var^2) / n with
    # mu4 = w^4 / 80. Bounds: 5 standard errors.
    n = flat.shape[0]
    var = width.square() / 12
    assert torch.all((flat.mean(0) - (low + high) / 2).abs() <= 5 * (var / n).sqrt())
    assert torch.all((flat.var(0) - var).abs() <= 5 * ((width**4 / 80 - var.square()) / n).sqrt() + 1e-12)
    # Spread over the whole box: the extremes are near the bounds.
    assert bool((flat[:, :2].min(0).values - low[:2] < 0.01 * width[:2]).all())
    assert bool((high[:2] - flat[:, :2].max(0).values < 0.01 * width[:2]).all())


def test_uniform_box_prior_from_states_and_errors() -> None:
    states = torch.randn(4, 25, 3, dtype=F64)
    prior = UniformBoxPrior.from_states(states)
    flat = states.reshape(-1, 3)
    assert torch.equal(prior.low, flat.min(0).values) and torch.equal(prior.high, flat.max(0).values)
    assert prior.state_dim == 3
    with pytest.raises(ValueError, match="high must be >= low"):
        UniformBoxPrior(torch.ones(2), torch.zeros(2))
    with pytest.raises(ValueError, match="equal 1-D shapes"):
        UniformBoxPrior(torch.zeros(2), torch.ones(3))


# --------------------------------------------------------------------------- maps


def test_fixed_linear_map_is_not_learnable() -> None:
    weight = torch.tensor([[2.0, -1.0, 0.5], [0.0, 1.0, 3.0]])
    fixed = LinearMap(3, 2, weight=weight, learnable=False)
    assert not fixed.layer.weight.requires_grad and not fixed.layer.bias.requires_grad
    assert not any(p.requires_grad for p in fixed.parameters())
    x = torch.randn(5, 3)
    torch.testing.assert_close(fixed(x), x @ weight.T)
    learned = LinearMap(3, 2, weight=weight)
    assert learned.layer.weight.requires_grad and not learned.layer.bias.requires_grad  # bias=False
    assert LinearMap(3, 2, bias=True).layer.bias.requires_grad
    with pytest.raises(ValueError, match=r"expected shape \(2, 3\)"):
        LinearMap(3, 2, weight=torch.ones(3, 2))


def test_residual_mlp_starts_at_its_linear_part(perturb) -> None:
    weight = torch.randn(2, 4)
    mlp = ResidualMLP(4, 2, hidden=(8, 8), linear_weight=weight)
    x = torch.randn(6, 4)
    torch.testing.assert_close(mlp(x), x @ weight.T)
    # The correction is live: its zero last layer receives a gradient, and once moved the
    # output departs from the linear part.
    mlp(x).square().sum().backward()
    assert float(mlp.correction[-1].weight.grad.abs().sum()) > 0
    perturb(mlp.correction, 0.3)
    assert not torch.allclose(mlp(x), x @ weight.T)
    square = ResidualMLP(3, 3, hidden=(4,))
    y = torch.randn(2, 3)
    torch.testing.assert_close(square(y), y)


@pytest.mark.parametrize("scale", [[1.0, 0.0], [1.0, -2.0], [math.nan, 1.0]])
def test_fixed_affine_rejects_non_positive_scales(scale: list[float]) -> None:
    with pytest.raises(ValueError, match="positive"):
        FixedAffine(torch.zeros(2), torch.tensor(scale))


def test_fixed_affine_map_and_log_det() -> None:
    affine = FixedAffine(torch.tensor([1.0, -2.0]), torch.tensor([2.0, 0.5]))
    torch.testing.assert_close(affine(torch.tensor([[3.0, -1.0]])), torch.tensor([[1.0, 2.0]]))
    torch.testing.assert_close(affine.log_abs_det(), torch.tensor(-math.log(2.0) - math.log(0.5)))
    with pytest.raises(ValueError, match="must match"):
        FixedAffine(torch.zeros(2), torch.ones(3))


# --------------------------------------------------------------------------- known models


def test_linear_gaussian_model_keeps_the_params_dtype(lgssm) -> None:
    """A float64 model must stay float64, so that float64 data can be filtered.

    Fails today: ``LinearMap`` copies the fixed weight into an ``EnsembleLinear`` created
    in the default dtype (``maps.py``: ``weight.to(self.layer.weight.dtype)``), so the
    transition and emission matrices are silently rounded to float32 and the filter
    then rejects float64 observations ("expected dtype torch.float32").
    """
    params = lgssm(2, 2)
    dynamics, measurement, prior = known_linear_gaussian(params)
    tensors = [*dynamics.parameters(), *dynamics.buffers(), *measurement.parameters(), *measurement.buffers()]
    assert {t.dtype for t in tensors if t.is_floating_point()} == {F64}
    torch.testing.assert_close(dynamics.mean_map.layer.weight, params.transition, rtol=0, atol=0)
    pf = build_filter(dynamics=dynamics, measurement=measurement, prior=prior, num_particles=10)
    outputs, _ = pf.filter(TensorDict({"observation": torch.randn(2, 3, 2, dtype=F64)}, [2, 3]))
    assert outputs["estimate"].dtype == F64


def test_linear_gaussian_model_densities(lgssm) -> None:
    params = lgssm(3, 2)
    dynamics, measurement, _ = known_linear_gaussian(params)
    dynamics, measurement = dynamics.double(), measurement.double()
    x_prev, x = torch.randn(2, 5, 3, dtype=F64), torch.randn(2, 5, 3, dtype=F64)
    y = torch.randn(2, 2, dtype=F64)
    expected = MultivariateNormal(x_prev @ params.transition.T, params.transition_cov).log_prob(x)
    torch.testing.assert_close(dynamics.log_prob(x, x_prev), expected, rtol=1e-5, atol=1e-5)
    expected = MultivariateNormal(x @ params.emission.T, params.emission_cov).log_prob(y[:, None])
    torch.testing.assert_close(measurement.log_prob(y, x), expected, rtol=1e-5, atol=1e-5)


def test_flow_measurement_integrates_to_one(perturb) -> None:
    """``p(y | x)`` of the learned measurement model is a density in ``y`` (2-D trapezoid)."""
    normaliser = FixedAffine(torch.tensor([1.0, -1.0], dtype=F64), torch.tensor([2.0, 1.5], dtype=F64))
    model = perturb(flow_measurement(3, 2, hidden=(8,), obs_normaliser=normaliser).double(), 0.3)
    x = torch.tensor([[[0.4, -0.3, 1.0]]], dtype=F64)
    points = 601
    # The model is y = normaliser^-1(mean + G(z; x)); the box covers +- 12 of the
    # observation's scales around the model's mean, found on a coarse grid first.
    axes = [torch.linspace(-40.0, 40.0, points, dtype=F64)] * 2
    for _ in range(2):
        gx, gy = torch.meshgrid(*axes, indexing="ij")
        grid = torch.stack([gx, gy], -1).reshape(-1, 2)
        with torch.no_grad():
            density = model.log_prob(grid[:, None].reshape(1, -1, 2)[0], x.expand(grid.shape[0], 1, 3)).exp()
        density = density.reshape(points, points)
        mass = float(torch.trapezoid(torch.trapezoid(density, axes[1], dim=1), axes[0]))
        weights = density.flatten() / density.sum()
        centre = (weights[:, None] * grid).sum(0)
        spread = ((weights[:, None] * (grid - centre).square()).sum(0)).sqrt()
        axes = [
            torch.linspace(float(c - 12 * s), float(c + 12 * s), points, dtype=F64)
            for c, s in zip(centre, spread)
        ]
    # Trapezoid on a fine grid over a smooth density: 1e-3 is a wide margin (see test_filter).
    assert abs(mass - 1.0) < 1e-3


# --------------------------------------------------------------------------- NF-DPF gradients


@pytest.mark.parametrize("variant", ["plain", "normalised", "ensemble"])
def test_gradients_reach_every_nf_dpf_parameter(variant: str) -> None:
    kwargs: dict = {"num_particles": 24, "hidden": (8,)}
    if variant == "normalised":
        kwargs["state_normaliser"] = FixedAffine(
            torch.tensor([1.0, -1.0, 0.0]), torch.tensor([2.0, 0.5, 1.0])
        )
        kwargs["obs_normaliser"] = FixedAffine(torch.tensor([0.5, 0.0]), torch.tensor([3.0, 1.0]))
    if variant == "ensemble":
        kwargs["ensemble_size"] = 2
    pf = nf_dpf(3, 2, GaussianPrior(torch.zeros(3), torch.eye(3)), **kwargs)
    # Flows and residual MLPs start at the identity (zero last layers), where the earlier
    # layers get exactly zero gradient; move away from it as a step of training would.
    with torch.no_grad():
        for p in pf.parameters():
            p.add_(0.1 * torch.randn_like(p))
    window = TensorDict({"observation": torch.randn(4, 5, 2)}, [4, 5])
    outputs, _ = pf.filter(window)
    (-outputs["log_evidence"].sum()).backward()
    named = dict(pf.named_parameters())
    for prefix in (
        "step.module.propose.dynamics",
        "step.module.propose.proposal",
        "step.module.likelihood.measurement",
    ):
        assert any(name.startswith(prefix) for name in named), prefix
    for name, p in named.items():
        if not p.requires_grad:
            continue
        assert p.grad is not None, name
        assert bool(torch.isfinite(p.grad).all()), name
        if variant == "ensemble":
            assert all(float(g.abs().sum()) > 0 for g in p.grad), name  # every member learns
        else:
            assert float(p.grad.abs().sum()) > 0, name


# --------------------------------------------------------------------------- NF-DPF, bootstrap


def test_bootstrap_nf_dpf_weighs_the_dynamics_draws_by_the_likelihood() -> None:
    """``nf_dpf(bootstrap=True)`` against a bootstrap filter written out with its own models.

    Per step the hand filter draws ``x_t ~ dynamics(x_{t-1})``, weighs by
    ``measurement.log_prob(y_t, x_t)``, records ``logsumexp - log N`` and resamples
    systematically, drawing the random numbers in the filter's order (prior, then per step the
    dynamics' noise and the offset), so every per-step value must agree to rounding.
    """
    prior = GaussianPrior(torch.zeros(3), torch.eye(3))
    pf = nf_dpf(3, 2, prior, num_particles=16, hidden=(8,), bootstrap=True, ess_threshold=1.0)
    assert not any(name.startswith("step.module.propose.proposal") for name, _ in pf.named_parameters())
    with torch.no_grad():
        for p in pf.parameters():
            p.add_(0.1 * torch.randn_like(p))
    y = torch.randn(4, 6, 2)
    torch.manual_seed(5)
    outputs, _ = pf.filter(TensorDict({"observation": y}, [4, 6]))
    dynamics = pf.step.module["propose"].dynamics
    measurement = pf.step.module["likelihood"].measurement
    torch.manual_seed(5)
    with torch.no_grad():
        x = prior.sample(4, 16)
        evidence, estimates = [], []
        for t in range(6):
            x = dynamics.sample(x)
            log_w = torch.log_softmax(measurement.log_prob(y[:, t], x), -1)
            evidence.append(torch.logsumexp(measurement.log_prob(y[:, t], x), -1) - math.log(16))
            estimates.append((log_w.exp().unsqueeze(-1) * x).sum(1))
            cdf = torch.cumsum(log_w.exp(), -1)
            offsets = (torch.arange(16.0) + torch.rand(4, 1)) / 16
            index = torch.searchsorted(cdf / cdf[:, -1:], offsets, right=True).clamp(max=15)
            x = torch.gather(x, 1, index.unsqueeze(-1).expand(-1, -1, 3))
    torch.testing.assert_close(outputs["estimate"].detach(), torch.stack(estimates, 1), rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(
        outputs["log_evidence"].detach(), torch.stack(evidence, 1), rtol=1e-4, atol=1e-4
    )


def test_bootstrap_nf_dpf_refuses_a_proposal() -> None:
    prior = GaussianPrior(torch.zeros(2), torch.eye(2))
    proposal = nf_dpf(2, 2, prior).step.module["propose"].proposal
    with pytest.raises(ValueError, match="bootstrap=True proposes from the dynamics"):
        nf_dpf(2, 2, prior, proposal=proposal, bootstrap=True)


def test_full_gaussian_noise_solves_its_inverse_factor_again_when_the_factor_changes() -> None:
    """The cached ``L^{-1}`` follows ``load_state_dict`` and dtype moves: the log-density stays
    that of ``torch.distributions.MultivariateNormal`` with the current covariance."""
    from oldpf_td.modules.noise import FullGaussianNoise

    residual = torch.randn(4, 3, dtype=torch.float64)
    first = torch.tensor([[2.0, 0.3, 0.0], [0.3, 1.0, 0.2], [0.0, 0.2, 0.5]], dtype=torch.float64)
    second = torch.diag(torch.tensor([0.5, 3.0, 1.5], dtype=torch.float64))
    noise = FullGaussianNoise(first).double()
    for cov in (first, second):
        noise.load_state_dict(FullGaussianNoise(cov).double().state_dict())
        reference = torch.distributions.MultivariateNormal(torch.zeros(3, dtype=torch.float64), cov)
        torch.testing.assert_close(noise.log_prob(residual), reference.log_prob(residual))
    as_float = noise.float()
    torch.testing.assert_close(as_float.log_prob(residual.float()), reference.log_prob(residual).float())
