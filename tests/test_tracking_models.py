"""Tests of the tracking-task components (oldpf_td.experiments.tasks.tracking.models)."""

from __future__ import annotations

import math

import pytest
import torch

from oldpf_td.experiments.tasks.tracking.models import (
    BearingEncoder,
    TrackingDynamics,
    TrackingMeasurement,
    bootstrap_tracking_filter,
    tracking_prior,
    tracking_state_normaliser,
)
from oldpf_td.experiments.tasks.tracking.simulator import (
    TrackingParams,
    initial_state,
    measurement_function,
    simulate_tracking,
    tracking_params,
    tracking_transition,
    wrap_angle,
)

F64 = torch.float64


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _pretrain_states(seed: int = 0, batch: int = 20, steps: int = 50, dtype=torch.float32) -> torch.Tensor:
    return simulate_tracking(tracking_params("pretrain"), batch, steps, generator=_gen(seed), dtype=dtype)[
        "state"
    ]


# ---------------------------------------------------------------- dynamics


@pytest.mark.parametrize("variant", ["code", "paper"])
def test_dynamics_without_noise_is_the_noise_free_transition(variant):
    params = tracking_params("online", variant)
    x_prev = _pretrain_states(dtype=F64)[:4, :6]  # (4, 6, 5): a batch of particle sets
    torch.manual_seed(0)
    x = TrackingDynamics(params, noise_inflation=0.0).sample(x_prev)
    expected = tracking_transition(
        x_prev, torch.zeros(4, 6, 2, dtype=F64), torch.zeros(4, 6, dtype=F64), params
    )
    assert x.shape == x_prev.shape and x.dtype == F64
    torch.testing.assert_close(x, expected, rtol=0.0, atol=0.0)


def test_learned_turn_matches_fixed_models_per_member_with_the_exact_gradient():
    x_prev = _pretrain_states(dtype=F64)[:4, :6]  # (4, 6, 5); members of 2 rows each
    learned = TrackingDynamics(tracking_params("pretrain"), 30.0, learn_turn=True, ensemble_size=2).double()
    with torch.no_grad():
        learned.a[1] = -3.0
    torch.manual_seed(0)
    x = learned.sample(x_prev)
    for member, a in ((0, 5.0), (1, -3.0)):
        fixed = TrackingDynamics(TrackingParams(a=a), 30.0)
        torch.manual_seed(0)
        expected = fixed.sample(x_prev)[2 * member : 2 * member + 2]
        torch.testing.assert_close(x[2 * member : 2 * member + 2], expected, rtol=0.0, atol=1e-12)
    # omega_t = a / ||v_{t-1}|| + u_omega: d(sum of member k's omega) / d a_k = sum of 1 / speed
    grad = torch.autograd.grad(x[..., 4].sum(), learned.a)[0]
    inverse_speed = 1.0 / torch.linalg.vector_norm(x_prev[..., 2:4], dim=-1)
    torch.testing.assert_close(grad, inverse_speed.reshape(2, -1).sum(-1))


@pytest.mark.parametrize("inflation", [1.0, 30.0])
def test_dynamics_noise_statistics_match_the_params(inflation):
    # In the paper variant the velocity update uses omega_{t-1}, so the velocity change
    # against the noise-free transition is exactly Ts * u_t, and the turn-rate change is u_omega.
    params = tracking_params("online", "paper")
    n = 40_000
    x_prev = initial_state(params, n, dtype=F64)
    dyn = TrackingDynamics(params, noise_inflation=inflation)
    torch.manual_seed(1)
    x = dyn.sample(x_prev)
    x_free = TrackingDynamics(params, noise_inflation=0.0).sample(x_prev)
    u = (x[:, 2:4] - x_free[:, 2:4]) / params.sampling_period
    u_omega = x[:, 4] - x_free[:, 4]
    assert dyn.velocity_noise_std == pytest.approx(params.velocity_noise_std * inflation)
    torch.testing.assert_close(
        u.std(0), torch.full((2,), dyn.velocity_noise_std, dtype=F64), rtol=0.03, atol=0
    )
    assert u.mean(0).abs().max() < 4 * dyn.velocity_noise_std / math.sqrt(n)
    assert abs(torch.corrcoef(u.T)[0, 1].item()) < 0.03
    assert u_omega.std().item() == pytest.approx(params.turn_noise_std * inflation, rel=0.03)
    # Position noise enters through B: Ts^2 / 2 times u_t.
    p_noise = x[:, :2] - x_free[:, :2]
    torch.testing.assert_close(p_noise, 0.5 * params.sampling_period**2 * u, rtol=1e-9, atol=1e-9)


def test_dynamics_code_variant_turn_noise_std():
    params = tracking_params("online", "code")
    x_prev = initial_state(params, 40_000, dtype=F64)
    torch.manual_seed(2)
    x = TrackingDynamics(params, noise_inflation=100.0).sample(x_prev)
    omega_free = params.a / torch.linalg.vector_norm(x_prev[:, 2:4], dim=-1)
    assert (x[:, 4] - omega_free).std().item() == pytest.approx(1e-4 * 100.0, rel=0.03)


def test_dynamics_has_no_density_and_checks_inputs():
    dyn = TrackingDynamics(tracking_params("online"))
    assert dyn.state_dim == 5
    x = torch.zeros(1, 3, 5)
    with pytest.raises(NotImplementedError, match="rank 2"):
        dyn.log_prob(x, x)
    with pytest.raises(ValueError, match="last dimension 5"):
        dyn.sample(torch.zeros(1, 3, 4))
    with pytest.raises(ValueError, match="noise_inflation"):
        TrackingDynamics(tracking_params("online"), noise_inflation=-1.0)
    with pytest.raises(ValueError, match="params"):
        TrackingDynamics("online")


# ---------------------------------------------------------------- measurement


def _log_prob_by_hand(residual: torch.Tensor, params: TrackingParams, scale: float = 1.0) -> torch.Tensor:
    sq = (residual**2).sum(-1)
    terms = []
    for w, s in zip(params.measurement_mixture_weights, params.measurement_mixture_stds):
        s = s * scale
        terms.append(math.log(w) - math.log(2 * math.pi) - 2 * math.log(s) - 0.5 * sq / s**2)
    return torch.logsumexp(torch.stack(terms, -1), -1)


@pytest.mark.parametrize("variant", ["code", "paper"])
def test_measurement_log_prob_at_the_true_state(variant):
    params = tracking_params("online", variant)
    data = simulate_tracking(params, 3, 40, generator=_gen(3), dtype=F64)
    m = TrackingMeasurement(params).double()
    y, x = data["observation"], data["state"]  # (3, 40, 2), (3, 40, 5)
    residual = y - measurement_function(x, params)
    residual = torch.stack([residual[..., 0], wrap_angle(residual[..., 1])], -1)
    for t in range(0, 40, 7):
        got = m.log_prob(y[:, t], x[:, t, None])  # (3, 1)
        assert got.shape == (3, 1)
        torch.testing.assert_close(got[:, 0], params.measurement_noise_log_prob(residual[:, t]))
        torch.testing.assert_close(got[:, 0], _log_prob_by_hand(residual[:, t], params))
    torch.testing.assert_close(m.predict(x), measurement_function(x, params))


def test_measurement_noise_scale_widens_the_noise():
    params = tracking_params("online", "code")
    data = simulate_tracking(params, 2, 10, generator=_gen(4), dtype=F64)
    y, x = data["observation"][:, 5], data["state"][:, 5, None]
    residual = TrackingMeasurement(params).double().residual(y, x)
    got = TrackingMeasurement(params, noise_scale=3.0).double().log_prob(y, x)
    torch.testing.assert_close(got, _log_prob_by_hand(residual, params, scale=3.0))
    with pytest.raises(ValueError, match="noise_scale"):
        TrackingMeasurement(params, noise_scale=0.0)


def test_bearing_residual_is_wrapped():
    params = tracking_params("online", "code")
    m = TrackingMeasurement(params).double()
    r = torch.tensor(params.sensor, dtype=F64)
    distance = 800.0
    angle = -math.pi + 0.01
    position = r + distance * torch.tensor([math.cos(angle), math.sin(angle)], dtype=F64)
    x = torch.cat([position, torch.tensor([1.0, 0.0, 0.0], dtype=F64)])[None, None]  # (1, 1, 5)
    rss = m.predict(x)[0, 0, 0]
    y = torch.stack([rss, torch.tensor(math.pi - 0.01, dtype=F64)])[None]  # (1, 2)
    residual = m.residual(y, x)[0, 0]
    assert residual[0].abs().item() < 1e-9
    assert residual[1].abs().item() == pytest.approx(0.02, abs=1e-9)
    expected = params.measurement_noise_log_prob(torch.tensor([0.0, 0.02], dtype=F64))
    torch.testing.assert_close(m.log_prob(y, x)[0, 0], expected)


def test_learnable_sensor_and_gain_get_gradients():
    params = tracking_params("online", "code")
    assert list(TrackingMeasurement(params).parameters()) == []
    m = TrackingMeasurement(params, learn_sensor=True, learn_gain=True)
    assert {n for n, _ in m.named_parameters()} == {"sensor", "gain_db", "beta"}
    torch.testing.assert_close(m.sensor.detach(), torch.tensor(params.sensor))
    assert m.gain_db.item() == pytest.approx(10 * math.log10(params.p0))
    assert m.beta.item() == pytest.approx(params.beta)
    data = simulate_tracking(params, 2, 20, generator=_gen(5))
    # Perturbed particles around the truth, so the gradient is not zero by symmetry.
    x = data["state"][:, 10, None] + torch.randn(2, 16, 5, generator=_gen(6)) * 30.0
    loss = -m.log_prob(data["observation"][:, 10], x).sum()
    loss.backward()
    for name, p in m.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, name


# ---------------------------------------------------------------- encoders, normaliser, prior


def test_bearing_encoder_hand_example_and_continuity():
    enc = BearingEncoder()
    assert enc.out_features == 3
    y = torch.tensor([[-70.0, math.pi / 2], [-60.0, math.pi]], dtype=F64)
    torch.testing.assert_close(enc(y), torch.tensor([[-1.0, 0.0, 1.0], [0.0, -1.0, 0.0]], dtype=F64))
    # Across the +-pi boundary the raw bearing jumps by ~2 pi; the features do not.
    eps = 1e-6
    just_below, just_above = torch.tensor([-60.0, math.pi - eps]), torch.tensor([-60.0, -math.pi + eps])
    assert (enc(just_below) - enc(just_above)).abs().max() < 1e-5
    assert enc(torch.zeros(2, 7, 2)).shape == (2, 7, 3)
    custom = BearingEncoder(rss_shift=-50.0, rss_scale=5.0)
    assert custom(torch.tensor([-40.0, 0.0]))[0].item() == pytest.approx(2.0)
    with pytest.raises(ValueError, match="rss_scale"):
        BearingEncoder(rss_scale=0.0)


def test_tracking_prior_covers_the_states_box():
    states = _pretrain_states()
    prior = tracking_prior(states)
    flat = states.reshape(-1, 5)
    torch.testing.assert_close(prior.low, flat.min(0).values)
    torch.testing.assert_close(prior.high, flat.max(0).values)
    torch.manual_seed(7)
    sample = prior.sample(3, 500)
    assert sample.shape == (3, 500, 5)
    assert ((sample >= prior.low) & (sample <= prior.high)).all()
    with pytest.raises(ValueError, match="last dimension 5"):
        tracking_prior(torch.zeros(3, 4))


def test_state_normaliser_keeps_omega_unstandardised():
    default = tracking_state_normaliser()
    torch.testing.assert_close(default.shift, torch.zeros(5))
    torch.testing.assert_close(default.scale, torch.tensor([1000.0, 1000.0, 50.0, 50.0, 0.1]))
    states = _pretrain_states()
    norm = tracking_state_normaliser(states)
    flat = states.reshape(-1, 5).double()
    assert norm.shift[4].item() == 0.0 and norm.scale[4].item() == pytest.approx(0.1)
    torch.testing.assert_close(norm.shift[:4], flat.mean(0)[:4].float())
    torch.testing.assert_close(norm.scale[:4], flat.std(0)[:4].float())
    # The online turn rate (a = -5) stays of order one, not ~1,800 pre-training spreads away.
    online_x0 = initial_state(tracking_params("online"), 1)
    assert norm(online_x0)[0, 4].abs().item() == pytest.approx(5.0 / 55.0 / 0.1, rel=1e-5)
    assert flat[:, 4].std().item() < 1e-3  # the spread the normaliser deliberately ignores


# ---------------------------------------------------------------- bootstrap filter with the true model

NUM_PARTICLES = 2000
# With the true std 0.01 the particles cannot correct from the wide initial box (position
# RMSE 360-1270 on 10 seeds). An inflation of 100 tracked on all 40 seeds tried (this test's
# set-up, seeds 0..39); 50 and 70 were slightly more accurate but lost the target on some seeds.
NOISE_INFLATION = 100.0


def _position_rmse(estimate: torch.Tensor, state: torch.Tensor, last: int = 50) -> float:
    err = estimate[0, -last:, :2] - state[0, -last:, :2]
    return err.pow(2).sum(-1).mean().sqrt().item()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_true_model_filter_beats_the_pretraining_model(seed):
    pretrain = _pretrain_states(seed)
    stream = simulate_tracking(tracking_params("online"), 1, 100, generator=_gen(1000 + seed))
    prior = tracking_prior(pretrain)
    # The box contains the online start in position and velocity (the code variant's
    # transition recomputes the turn rate from the velocity, so omega's range is irrelevant).
    x0 = initial_state(tracking_params("online"), 1)[0]
    assert ((x0[:4] >= prior.low[:4]) & (x0[:4] <= prior.high[:4])).all()
    rmse = {}
    for stage in ("online", "pretrain"):
        torch.manual_seed(seed)
        pf = bootstrap_tracking_filter(
            tracking_params(stage), NUM_PARTICLES, prior, noise_inflation=NOISE_INFLATION
        )
        with torch.no_grad():
            outputs, particles = pf.filter(stream.select("observation"))
        assert not torch.isnan(outputs["estimate"]).any()
        assert torch.isfinite(outputs["log_evidence"]).all()
        assert particles.batch_size == (1, NUM_PARTICLES)
        rmse[stage] = _position_rmse(outputs["estimate"], stream["state"])
    # Seen on seeds 0..39: true model 52-103, believing a = +5 623-1242, ratio >= 6.5
    # (seeds 0, 1, 2: 72 / 67 / 72 against 826 / 818 / 955).
    assert rmse["online"] < 150.0, rmse
    assert rmse["pretrain"] > 3.0 * rmse["online"], rmse


def test_ensemble_measurement_members_equal_stand_alone_models():
    # Each member's sensor, gain and beta act on its own rows only: an ensemble of 3 equals
    # 3 stand-alone models carrying the members' values, row block by row block.
    params = tracking_params("online", "code")
    ensemble = TrackingMeasurement(params, True, True, ensemble_size=3).double()
    assert ensemble.sensor.shape == (3, 2) and ensemble.gain_db.shape == (3,)
    with torch.no_grad():
        ensemble.sensor.add_(torch.tensor([[0.0, 0.0], [50.0, -20.0], [-300.0, 100.0]], dtype=F64))
        ensemble.gain_db.add_(torch.tensor([0.0, 3.0, -5.0], dtype=F64))
        ensemble.beta.mul_(torch.tensor([1.0, 1.2, 0.8], dtype=F64))
    data = simulate_tracking(params, 6, 12, generator=_gen(7), dtype=F64)  # 2 streams per member
    y = data["observation"][:, 11]
    x = data["state"][:, 11, None] + 40.0 * torch.randn(6, 8, 5, generator=_gen(8), dtype=F64)
    got = ensemble.log_prob(y, x)
    for k in range(3):
        single = TrackingMeasurement(params, True, True).double()
        with torch.no_grad():
            single.sensor.copy_(ensemble.sensor[k])
            single.gain_db.copy_(ensemble.gain_db[k])
            single.beta.copy_(ensemble.beta[k])
        rows = slice(2 * k, 2 * k + 2)
        torch.testing.assert_close(got[rows], single.log_prob(y[rows], x[rows]))
    with pytest.raises(ValueError, match="multiple of the ensemble size 3"):
        ensemble.log_prob(y[:4], x[:4])
