"""Which parts of the linear Gaussian form learn, and how the diagonal noise is parameterised
and read back (issue 36, item 3)."""

from __future__ import annotations

import math

import pytest
import torch

from oldpf_td.data.lgssm import lgssm_params
from oldpf_td.modules.learned_linear_gaussian import (
    LEARNABLE,
    learned_linear_gaussian,
    linear_gaussian_values,
)
from oldpf_td.modules.noise import DiagonalGaussianNoise, log_scale_limit, standard_normal_log_prob

F64 = torch.float64


# --------------------------------------------------------------------------- the two parameterisations


@pytest.mark.parametrize("ensemble_size", [None, 3])
def test_the_default_parameterisation_is_the_log_scale_itself(ensemble_size) -> None:
    scale = torch.tensor([0.05, 1.0, 30.0, 5e3])
    noise = DiagonalGaussianNoise(4, scale, ensemble_size=ensemble_size)
    expected_raw = torch.log(scale) if ensemble_size is None else torch.log(scale).expand(ensemble_size, 4)
    assert noise.parameterisation == "log" and torch.equal(noise.raw, expected_raw)
    dynamics, _ = learned_linear_gaussian(lgssm_params(2), learn=["process_noise"])
    assert dynamics.noise.parameterisation == "log"


@pytest.mark.parametrize("ensemble_size", [None, 3])
def test_the_bounded_parameterisation_is_the_sigmoid_to_the_bit(ensemble_size) -> None:
    scale = torch.tensor([0.05, 1.0, 30.0])
    noise = DiagonalGaussianNoise(3, scale, ensemble_size=ensemble_size, parameterisation="bounded")
    lo, hi = -9.0, 8.0
    raw = torch.logit((torch.log(scale) - lo) / (hi - lo))
    expected_raw = raw if ensemble_size is None else raw.expand(ensemble_size, 3)
    assert torch.equal(noise.raw, expected_raw)
    assert list(dict(noise.state_dict())) == ["raw", "log_inflation"]
    with torch.no_grad():
        noise.raw.add_(torch.linspace(-3.0, 3.0, noise.raw.numel()).reshape(noise.raw.shape))
    log_scale = lo + (hi - lo) * torch.sigmoid(noise.raw.detach()) + 0.0
    residual = torch.randn(6, 5, 3, generator=torch.Generator().manual_seed(0))
    per_row = log_scale if ensemble_size is None else log_scale.repeat_interleave(2, 0).unsqueeze(1)
    assert torch.equal(noise.log_scale(residual).detach(), per_row)
    z = residual * torch.exp(-per_row)
    expected = standard_normal_log_prob(z) - per_row.sum(-1)
    assert torch.equal(noise.log_prob(residual).detach(), expected)


# --------------------------------------------------------------------------- read-back


@pytest.mark.parametrize("parameterisation", ["bounded", "log"])
def test_std_variance_and_covariance_read_back_the_constructed_values(parameterisation) -> None:
    scale = torch.tensor([0.3, 1.0, 2.5], dtype=F64)
    noise = DiagonalGaussianNoise(3, scale, parameterisation=parameterisation)
    torch.testing.assert_close(noise.std, scale, rtol=1e-14, atol=0)
    torch.testing.assert_close(noise.variance, scale.square(), rtol=1e-14, atol=0)
    torch.testing.assert_close(noise.covariance, torch.diag(scale.square()), rtol=1e-14, atol=0)
    assert noise.std.shape == (3,) and not noise.std.requires_grad and noise.raw.requires_grad
    by_variance = DiagonalGaussianNoise(3, variance=scale.square(), parameterisation=parameterisation)
    torch.testing.assert_close(by_variance.std, scale, rtol=1e-14, atol=0)
    noise.set_inflation(2.0)
    torch.testing.assert_close(noise.std, 2 * scale, rtol=1e-14, atol=0)


def test_an_exact_log_scale_reads_back_exactly() -> None:
    noise = DiagonalGaussianNoise(2, torch.tensor([1.0, 1.0], dtype=F64), parameterisation="log")
    assert torch.equal(noise.std, torch.ones(2, dtype=F64))
    assert torch.equal(noise.covariance, torch.eye(2, dtype=F64))


def test_scale_and_variance_together_are_refused() -> None:
    with pytest.raises(ValueError, match="not both"):
        DiagonalGaussianNoise(2, scale=1.0, variance=1.0)


@pytest.mark.parametrize("learnable", [True, False])
@pytest.mark.parametrize("parameterisation", ["bounded", "log"])
def test_ensemble_members_take_their_own_initial_scale(learnable, parameterisation) -> None:
    scale = torch.tensor([[0.1, 0.2], [1.0, 2.0], [5.0, 0.5]], dtype=F64)
    noise = DiagonalGaussianNoise(
        2, scale, learnable=learnable, ensemble_size=3, parameterisation=parameterisation
    )
    assert isinstance(noise.raw, torch.nn.Parameter) == learnable
    torch.testing.assert_close(noise.std, scale, rtol=1e-13, atol=0)
    rows = noise.scale(torch.zeros(6, 4, 2, dtype=F64))  # two streams a member
    torch.testing.assert_close(rows[:, 0], scale.repeat_interleave(2, 0), rtol=1e-13, atol=0)
    assert noise.covariance.shape == (3, 2, 2)
    with pytest.raises(ValueError, match=r"expected one value, \(2,\) or \(3, 2\)"):
        DiagonalGaussianNoise(2, scale[:2], ensemble_size=3)


# --------------------------------------------------------------------------- the unbounded log-scale


def test_the_log_parameterisation_holds_a_variance_the_bounds_refuse() -> None:
    with pytest.raises(ValueError, match="outside the allowed range"):
        DiagonalGaussianNoise(1, variance=2.5e7, parameterisation="bounded")  # std 5000, log 8.5 > 8
    noise = DiagonalGaussianNoise(1, variance=2.5e7)  # the default, "log"
    torch.testing.assert_close(noise.variance, torch.tensor([2.5e7]), rtol=1e-6, atol=0)
    torch.testing.assert_close(noise.scale(torch.zeros(1, 1)), torch.tensor([5000.0]), rtol=1e-6, atol=0)


def test_the_log_parameterisation_has_the_analytic_gradient() -> None:
    # log N(r; 0, e^{2s}) = -r^2 e^{-2s} / 2 - s - log(2 pi) / 2, so d/ds = r^2 e^{-2s} - 1.
    noise = DiagonalGaussianNoise(2, variance=torch.tensor([2.5e7, 0.01], dtype=F64), parameterisation="log")
    residual = torch.tensor([[3000.0, -0.2], [-8000.0, 0.05]], dtype=F64)
    noise.log_prob(residual).sum().backward()
    s = noise.raw.detach()
    expected = (residual.square() * torch.exp(-2 * s)).sum(0) - residual.shape[0]
    torch.testing.assert_close(noise.raw.grad, expected, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(s, 0.5 * torch.log(torch.tensor([2.5e7, 0.01], dtype=F64)), rtol=0, atol=0)


@pytest.mark.parametrize("value", [50.0, -50.0, math.nan])
def test_the_log_parameterisation_refuses_an_overflowing_scale(value) -> None:
    noise = DiagonalGaussianNoise(2, scale=1.0, parameterisation="log")
    with torch.no_grad():
        noise.raw[1] = value  # float32: exp(2 * 50) overflows
    with pytest.raises(FloatingPointError, match=r"overflows torch\.float32"):
        noise.log_prob(torch.zeros(3, 2))
    wide = DiagonalGaussianNoise(2, scale=torch.ones(2, dtype=F64), parameterisation="log")
    with torch.no_grad():
        wide.raw[1] = value
    if math.isnan(value):
        with pytest.raises(FloatingPointError, match="NaN"):
            wide.log_prob(torch.zeros(3, 2, dtype=F64))
    else:  # float64 holds it, unclamped
        assert abs(value) < log_scale_limit(F64)
        assert wide.std[1].item() == math.exp(value)


def test_the_parameterisation_options_are_checked() -> None:
    with pytest.raises(ValueError, match="'bounded', 'log'"):
        DiagonalGaussianNoise(2, parameterisation="softplus")
    with pytest.raises(ValueError, match="bounded"):
        DiagonalGaussianNoise(2, parameterisation="log", max_log_scale=3.0)
    with pytest.raises(ValueError, match="positive and finite"):
        DiagonalGaussianNoise(2, scale=0.0, parameterisation="log")


# --------------------------------------------------------------------------- learn=[...]


def _learning(dynamics, measurement) -> set[str]:
    named = [(f"dynamics.{n}", p) for n, p in dynamics.named_parameters()]
    named += [(f"measurement.{n}", p) for n, p in measurement.named_parameters()]
    return {name for name, p in named if p.requires_grad}


_NAMES = {
    "transition": "dynamics.mean_map.layer.weight",
    "emission": "measurement.mean_map.layer.weight",
    "process_noise": "dynamics.noise.raw",
    "observation_noise": "measurement.noise.raw",
}


@pytest.mark.parametrize(
    "learn",
    [(), ("transition",), ("emission", "observation_noise"), ("process_noise",), LEARNABLE],
)
@pytest.mark.parametrize("ensemble_size", [None, 2])
def test_learn_makes_exactly_those_parameters_require_grad(learn, ensemble_size) -> None:
    models = learned_linear_gaussian(lgssm_params(2), ensemble_size, learn=learn)
    assert _learning(*models) == {_NAMES[name] for name in learn}


def test_the_default_and_learn_noise_are_the_named_choices() -> None:
    params = lgssm_params(2)
    assert _learning(*learned_linear_gaussian(params)) == {_NAMES["transition"], _NAMES["emission"]}
    assert _learning(*learned_linear_gaussian(params, learn_noise=True)) == set(_NAMES.values())
    with pytest.raises(ValueError, match="not both"):
        learned_linear_gaussian(params, learn_noise=True, learn=("transition",))


def test_an_unknown_name_is_refused_naming_the_accepted_ones() -> None:
    accepted = "'transition', 'emission', 'process_noise', 'observation_noise'"
    with pytest.raises(ValueError, match=rf"unknown 'Q'; the accepted names are {accepted}$"):
        learned_linear_gaussian(lgssm_params(2), learn=("transition", "Q"))


@pytest.mark.parametrize("ensemble_size", [None, 3])
def test_the_values_read_back_are_the_initial_model(ensemble_size) -> None:
    params = lgssm_params(3, "pretrain", "paper")
    dynamics, measurement = learned_linear_gaussian(
        params, ensemble_size, learn=LEARNABLE, noise_parameterisation="log"
    )
    values = linear_gaussian_values(dynamics, measurement)
    expected = {
        "transition": params.transition,
        "emission": params.emission,
        "process_noise": params.transition_cov,
        "observation_noise": params.emission_cov,
    }
    for name, value in expected.items():
        wanted = value if ensemble_size is None else value.expand(ensemble_size, *value.shape)
        torch.testing.assert_close(values[name], wanted, rtol=1e-6, atol=0)
        assert not values[name].requires_grad
    assert dynamics.noise.parameterisation == measurement.noise.parameterisation == "log"
