"""The defensive mixture proposal, the robust transition and the sensor-inversion proposal."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from test_filter import _assert_means_match as assert_means_match

from oldpf_td.data.kalman import kalman_filter
from oldpf_td.experiments.tasks.tracking.models import (
    SensorInversionProposal,
    TrackingMeasurement,
    tracking_birth,
    tracking_prior,
)
from oldpf_td.experiments.tasks.tracking.simulator import simulate_tracking, tracking_params
from oldpf_td.modules.defensive import (
    IndependentGaussian,
    MixtureProposal,
    RobustTransition,
    TransitionProposal,
    defend,
)
from oldpf_td.modules.filter import build_filter
from oldpf_td.modules.linear_gaussian import (
    identity_measurement,
    known_linear_gaussian,
    linear_gaussian_dynamics,
    random_walk_dynamics,
)
from oldpf_td.modules.nfdpf import flow_dynamics
from oldpf_td.modules.priors import GaussianPrior
from oldpf_td.online import step_errors

F64 = torch.float64


def _gaussian(mean: float, scale: float) -> IndependentGaussian:
    return IndependentGaussian(torch.tensor([mean]), torch.tensor([scale]))


def test_mixture_log_q_is_the_mixture_density_at_the_draws():
    torch.manual_seed(0)
    main, defensive = _gaussian(0.0, 1.0), _gaussian(5.0, 2.0)
    q = MixtureProposal(main, defensive, fraction=0.3)
    x, log_q = q.sample(torch.zeros(2, 500, 1), torch.zeros(2, 1))
    x64 = x.double()
    exact = torch.log(
        0.7 * torch.exp(torch.distributions.Normal(0.0, 1.0).log_prob(x64))
        + 0.3 * torch.exp(torch.distributions.Normal(5.0, 2.0).log_prob(x64))
    ).squeeze(-1)
    torch.testing.assert_close(log_q.double(), exact, atol=1e-5, rtol=0)
    torch.testing.assert_close(q.log_prob(x, None, None), log_q)


def test_mixture_importance_weights_integrate_a_density_to_one():
    # E_q[p(x) / q(x)] = 1 for a normalised p; 20,000 draws: MC std of the mean below 0.02.
    torch.manual_seed(1)
    q = MixtureProposal(_gaussian(0.0, 1.0), _gaussian(4.0, 3.0), fraction=0.25)
    x, log_q = q.sample(torch.zeros(1, 20_000, 1), torch.zeros(1, 1))
    log_p = torch.distributions.Normal(1.0, 1.5).log_prob(x).squeeze(-1)
    ratio = (log_p - log_q).exp()
    assert abs(ratio.mean().item() - 1.0) < 4 * ratio.std().item() / math.sqrt(ratio.numel())
    share = (x.squeeze(-1) > 2.5).float().mean().item()  # mostly the defensive component
    normal = torch.distributions.Normal(0.0, 1.0)
    expected = 0.75 * (1 - normal.cdf(torch.tensor(2.5))) + 0.25 * (1 - normal.cdf(torch.tensor(-0.5)))
    assert abs(share - expected.item()) < 4 * math.sqrt(expected * (1 - expected) / x.numel())


def test_robust_transition_density_and_draws():
    torch.manual_seed(2)
    birth = _gaussian(0.0, 10.0)
    robust = RobustTransition(random_walk_dynamics(1, 0.5), birth, jump=0.2)
    x_prev = torch.full((1, 20_000, 1), 3.0)
    x = torch.linspace(-30, 30, 7).reshape(1, 7, 1)
    exact = torch.log(
        0.8 * torch.distributions.Normal(3.0, 0.5).log_prob(x.double()).exp()
        + 0.2 * torch.distributions.Normal(0.0, 10.0).log_prob(x.double()).exp()
    ).squeeze(-1)
    torch.testing.assert_close(robust.log_prob(x, x_prev[:, :7]).double(), exact, atol=1e-5, rtol=0)
    far = (robust.sample(x_prev) - 3.0).abs() > 3.0  # 6 std of the dynamics: births only
    birth_far = (
        1
        - (birth_cdf := torch.distributions.Normal(0.0, 10.0).cdf)(torch.tensor(6.0))
        + birth_cdf(torch.tensor(0.0))
    )
    expected = 0.2 * birth_far.item()
    assert abs(far.float().mean().item() - expected) < 4 * math.sqrt(expected * (1 - expected) / far.numel())


@pytest.mark.parametrize("bad", [0.0, 1.0, -0.1, True])
def test_probabilities_outside_zero_one_are_refused(bad):
    with pytest.raises(ValueError, match="strictly between 0 and 1"):
        MixtureProposal(_gaussian(0, 1), _gaussian(0, 1), fraction=bad)
    with pytest.raises(ValueError, match="jump"):
        RobustTransition(random_walk_dynamics(1), _gaussian(0, 1), jump=bad)


def test_transition_proposal_does_not_own_the_dynamics_parameters():
    dynamics = flow_dynamics(2)
    assert len(list(dynamics.parameters())) > 0
    assert list(TransitionProposal(dynamics).parameters()) == []


def test_defended_filter_matches_the_kalman_filter_with_a_negligible_jump(lgssm, observations, window):
    # A defensive share changes the proposal only: the weights stay exact, so with a jump
    # probability of 1e-12 (the model unchanged to float64 precision) the filtering means of
    # 32 independent runs match the Kalman means, by the t-test of test_filter.
    torch.manual_seed(3)
    params = lgssm(2, 2)
    y = observations(params, 15)
    dynamics, measurement, prior = known_linear_gaussian(params)
    broad = IndependentGaussian(torch.zeros(2, dtype=F64), torch.full((2,), 5.0, dtype=F64))
    robust, proposal = defend(dynamics, None, broad, broad, fraction=0.2, jump=1e-12)
    pf = build_filter(
        dynamics=robust, proposal=proposal, measurement=measurement, prior=prior, num_particles=1000
    ).double()
    with torch.no_grad():
        outputs, _ = pf.filter(window(y, 32))
    assert_means_match(outputs["estimate"], kalman_filter(params, y))


def _tracking_case(num_steps: int = 300):
    gen = torch.Generator().manual_seed(5)
    pretrain = simulate_tracking(tracking_params("pretrain"), 20, 50, generator=gen)
    stream = simulate_tracking(tracking_params("online"), 1, num_steps, generator=gen)
    return tracking_prior(pretrain.get("state")), stream


def _velocity_dynamics():
    """A constant-velocity Gaussian model (the filter does not know the turn)."""
    transition = torch.eye(5)
    transition[0, 2] = transition[1, 3] = 5.0
    cov = torch.diag(torch.tensor([30.0, 30.0, 10.0, 10.0, 0.01]) ** 2)
    return linear_gaussian_dynamics(transition, cov)


def _run_with_jump(pf, stream, at: int, offset: float) -> tuple[torch.Tensor, float]:
    """Per-step errors, the cloud moved ``offset`` metres east after step ``at``, and how far
    the moved cloud's mean position was from the target."""
    observation = stream.select("observation")
    with torch.no_grad():
        first, particles = pf.filter(observation[:, :at])
        particles.set("x", particles.get("x") + torch.tensor([offset, 0.0, 0.0, 0.0, 0.0]))
        moved = (particles.get("x")[0, :, :2].mean(0) - stream.get("state")[0, at - 1, :2]).norm().item()
        rest, _ = pf.filter(observation[:, at:], particles)
    estimate = torch.cat([first["estimate"], rest["estimate"]], 1)
    return step_errors(estimate, stream.get("state"))[0], moved


@pytest.mark.parametrize("defended", [True, False])
def test_a_lost_filter_comes_back_within_100_steps_only_with_the_defensive_share(defended):
    torch.manual_seed(6)
    prior, stream = _tracking_case()
    measurement = TrackingMeasurement(tracking_params("pretrain"))
    dynamics, proposal = _velocity_dynamics(), None
    if defended:
        birth = tracking_birth(tracking_params("pretrain"))
        dynamics, proposal = defend(dynamics, None, SensorInversionProposal(measurement), birth)
    pf = build_filter(  # resampling every step, as the experiments do (adaptive resampling lets
        # the undefended cloud spread and come back by itself here)
        dynamics=dynamics, proposal=proposal, measurement=measurement, prior=prior, num_particles=100,
        ess_threshold=1.0,
    )
    errors, moved = _run_with_jump(pf, stream, at=100, offset=5000.0)
    state = stream.get("state")[0]
    constant_at_mean = (state - state.mean(0)).norm(dim=-1).mean().item()
    assert moved > 4000.0  # the carried cloud really was moved away
    recovered = errors[200:300].mean().item()
    if defended:
        assert recovered < constant_at_mean
    else:
        assert recovered > constant_at_mean  # the test can fail: without it the filter stays lost


def test_sensor_inversion_log_q_is_the_change_of_variables_of_its_draw():
    # x = f(eps) for the proposal's standard-normal draw eps; log q(x) must equal
    # log N(eps) - log |det df/deps|, with the Jacobian taken by autograd.
    torch.manual_seed(7)
    measurement = TrackingMeasurement(tracking_params("pretrain"), learn_sensor=True, learn_gain=True)
    q = SensorInversionProposal(measurement, inflation=1.5, velocity_std=7.0, turn_std=0.03)
    x_prev = torch.tensor([[[300.0, -200.0, 20.0, 40.0, 0.09]]], dtype=torch.float64)
    y = torch.tensor([[-58.0, -0.4]], dtype=torch.float64)
    measurement.double()
    eps = torch.randn(5, dtype=torch.float64)

    def draw(e: torch.Tensor) -> torch.Tensor:
        generator_state = torch.random.get_rng_state()
        original = torch.randn
        torch.randn = lambda *shape, **kw: e.reshape(1, 1, 5)
        try:
            return q.sample(x_prev, y)[0].reshape(5)
        finally:
            torch.randn = original
            torch.random.set_rng_state(generator_state)

    x = draw(eps)
    jacobian = torch.autograd.functional.jacobian(draw, eps)
    expected = torch.distributions.Normal(0.0, 1.0).log_prob(eps).sum() - torch.linalg.slogdet(jacobian)[1]
    got = q.log_prob(x.reshape(1, 1, 5), x_prev, y).reshape(())
    torch.testing.assert_close(got, expected, atol=1e-6, rtol=1e-8)
    assert all(p.grad is None for p in measurement.parameters())  # its constants are read detached


def test_sensor_inversion_refuses_another_measurement_model():
    with pytest.raises(ValueError, match="TrackingMeasurement"):
        SensorInversionProposal(torch.nn.Linear(5, 2))


def test_defended_tracking_filter_runs_in_an_ensemble():
    torch.manual_seed(8)
    prior, stream = _tracking_case(20)
    params = tracking_params("pretrain")
    measurement = TrackingMeasurement(params, True, True, ensemble_size=2)
    dynamics, proposal = defend(
        _velocity_dynamics(), None, SensorInversionProposal(measurement), tracking_birth(params)
    )
    pf = build_filter(
        dynamics=dynamics, proposal=proposal, measurement=measurement, prior=prior, num_particles=50
    )
    window = TensorDict({"observation": stream.get("observation").expand(2, 20, 2)}, [2, 20])
    outputs, _ = pf.filter(window)
    assert bool(torch.isfinite(outputs["log_evidence"]).all())


def test_the_defended_bootstrap_filter_evaluates_the_dynamics_density_once_a_step(monkeypatch):
    # The mixture proposal and the robust transition both need log p(x_t | x_{t-1}) at the
    # same particles: the TransitionProposal hands the second its value (same tensors only).
    calls = []
    dynamics = random_walk_dynamics(2)
    original = type(dynamics).log_prob
    monkeypatch.setattr(type(dynamics), "log_prob", lambda self, *a: calls.append(1) or original(self, *a))
    broad = IndependentGaussian(torch.zeros(2), torch.full((2,), 10.0))
    robust, proposal = defend(dynamics, None, broad, broad)
    pf = build_filter(
        dynamics=robust,
        proposal=proposal,
        measurement=identity_measurement(2),
        prior=GaussianPrior(torch.zeros(2), torch.eye(2)),
        num_particles=20,
    )
    pf.filter(TensorDict({"observation": torch.randn(2, 6, 2)}, [2, 6]))
    assert len(calls) == 6
    x, x_prev = torch.randn(1, 3, 2), torch.randn(1, 3, 2)
    first = proposal.main.log_prob(x, x_prev, None)
    assert proposal.main.log_prob(x, x_prev, None) is first  # the very same tensors: no recomputation
    torch.testing.assert_close(proposal.main.log_prob(x.clone(), x_prev, None), first)
    assert len(calls) == 8
