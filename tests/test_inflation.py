"""The dynamics' noise inflation and its calibration by held-out evidence.

References: the exact Gaussian density of the widened noise; the exact Kalman log-likelihood
of the same linear Gaussian model with its process noise widened by each candidate factor.
"""

from __future__ import annotations

import math

import pytest
import torch

from oldpf_td.addons.inflation import calibrate_inflation, dynamics_noises
from oldpf_td.data.kalman import kalman_filter
from oldpf_td.data.lgssm import simulate_lgssm
from oldpf_td.modules.dynamics import FlowDynamics
from oldpf_td.modules.filter import build_filter
from oldpf_td.modules.linear_gaussian import LGSSMParams, linear_gaussian_measurement
from oldpf_td.modules.maps import LinearMap
from oldpf_td.modules.noise import DiagonalGaussianNoise
from oldpf_td.modules.priors import GaussianPrior

TRUE_Q = 0.5  # process-noise variance of the 1-d model
SHARP = 0.05  # the learned-too-sharp standard deviation the filter starts from (1/14 of the truth)


def test_inflation_widens_the_density_and_the_draws_exactly():
    noise = DiagonalGaussianNoise(2, scale=torch.tensor([0.5, 2.0]), ensemble_size=2)
    residual = torch.tensor([[[0.3, -1.0]], [[0.3, -1.0]]])
    before = noise.log_prob(residual)
    noise.set_inflation(torch.tensor([1.0, 3.0]))
    widened = noise.log_prob(residual)
    assert torch.equal(widened[0], before[0])  # a factor of 1 changes nothing, to the bit
    scales = torch.tensor([1.5, 6.0])
    exact = -0.5 * ((residual[1, 0] / scales) ** 2).sum() - scales.log().sum() - math.log(2 * math.pi)
    torch.testing.assert_close(widened[1, 0], exact)
    torch.manual_seed(0)
    draws = noise.sample(torch.zeros(2, 4000, 2))
    torch.testing.assert_close(draws.std(1), torch.tensor([[0.5, 2.0], [1.5, 6.0]]), rtol=0.05, atol=0)
    with pytest.raises(ValueError, match="inflation factor must be finite and positive"):
        noise.set_inflation(0.0)
    with pytest.raises(ValueError, match=r"one value or one a member \(2\), got shape \(3,\)"):
        noise.set_inflation(torch.ones(3))


def _model() -> LGSSMParams:
    one = torch.ones(1, 1)
    return LGSSMParams(0.9 * one, TRUE_Q * one, one, 0.1 * one, torch.zeros(1), one)


def _filter(particles: int):
    params = _model()
    dynamics = FlowDynamics(
        1, LinearMap(1, 1, params.transition, learnable=False), DiagonalGaussianNoise(1, SHARP)
    )
    prior = GaussianPrior(params.initial_mean, params.initial_cov)
    measurement = linear_gaussian_measurement(params.emission, params.emission_cov)
    return build_filter(dynamics=dynamics, measurement=measurement, prior=prior, num_particles=particles)


def test_calibration_picks_the_factor_of_the_exact_evidence():
    # The exact Kalman log-likelihood of the model whose process noise is SHARP * k peaks at
    # k = 14 (the true noise) on the grid; the particle filter's held-out evidence at N = 512 on
    # 16 trajectories of 30 steps must choose the same factor (the neighbours are 4-5 nats a
    # trajectory lower in the exact evidence, its Monte Carlo error about 0.1).
    factors = [1.0, 4.0, 14.0, 50.0]
    data = simulate_lgssm(_model(), 16, 30, generator=torch.Generator().manual_seed(3))
    exact = []
    for k in factors:
        widened = _model()
        widened = LGSSMParams(
            widened.transition,
            torch.full((1, 1), (SHARP * k) ** 2),
            widened.emission,
            widened.emission_cov,
            widened.initial_mean,
            widened.initial_cov,
        )
        exact.append(
            kalman_filter(widened.to(dtype=torch.float64), data.get("observation").double())
            .log_likelihood_increments.sum(-1)
            .mean()
            .item()
        )
    best = factors[max(range(len(factors)), key=exact.__getitem__)]
    assert best == 14.0, exact
    pf = _filter(512)
    choice = calibrate_inflation(pf, data, factors)
    assert choice.chosen.tolist() == [best]
    (noise,) = dynamics_noises(pf)
    torch.testing.assert_close(noise.scale(torch.zeros(1, 1)), torch.tensor([SHARP * best]))
    # At the chosen (true) noise the filter's estimate is the exact evidence within its Monte
    # Carlo error; far too sharp, it is far below it (the Jensen gap that the choice avoids).
    chosen = factors.index(best)
    assert abs(choice.evidence[chosen, 0].item() - exact[chosen]) < 0.5, (choice.evidence, exact)
    assert choice.evidence[0, 0].item() < exact[0] - 5.0


def test_calibration_refuses_what_it_cannot_do():
    pf = _filter(8)
    data = simulate_lgssm(_model(), 3, 5, generator=torch.Generator().manual_seed(0))
    with pytest.raises(ValueError, match="factors: expected positive numbers"):
        calibrate_inflation(pf, data, [1.0, -2.0])
    with pytest.raises(ValueError, match="3 rows do not split into 2 members"):
        calibrate_inflation(pf, data, [1.0], ensemble_size=2)
