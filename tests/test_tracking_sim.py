"""Tests of the maneuvering-target tracking model and simulator (the tracking task's `simulator`)."""

from __future__ import annotations

import math

import pytest
import torch
from torch import distributions as D

from oldpf_td.experiments.tasks.tracking.simulator import (
    TrackingParams,
    initial_state,
    invert_observations,
    measurement_function,
    noise_gain,
    simulate_tracking,
    tracking_params,
    tracking_transition,
    turn_matrix,
    turn_move,
    wrap_angle,
)

F64 = torch.float64
CODE_STD = math.sqrt((0.7 * 0.4) ** 2 + (0.3 * 0.25) ** 2)


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _velocities(params: TrackingParams, data) -> torch.Tensor:
    """(B, T + 1, 2): v_0..v_T."""
    b = data.batch_size[0]
    v0 = initial_state(params, b, dtype=F64)[:, None, 2:4]
    return torch.cat([v0, data["state"][..., 2:4].to(F64)], dim=1)


@pytest.mark.parametrize("variant", ["code", "paper"])
@pytest.mark.parametrize("a", [5.0, -5.0])
def test_turn_direction_follows_the_sign_of_a(variant, a):
    params = TrackingParams(a=a, variant=variant)
    data = simulate_tracking(params, 20, 50, generator=_gen(0), dtype=F64)
    v = _velocities(params, data)
    cross = v[:, :-1, 0] * v[:, 1:, 1] - v[:, :-1, 1] * v[:, 1:, 0]
    # |v|^2 sin(a / |v| Ts) is about 1.3e3 against noise of order |v| Ts sigma_u (<= 30):
    # every step turns the right way.
    frac = (torch.sign(cross) == math.copysign(1.0, a)).double().mean().item()
    assert frac >= 0.99
    # The position orbit is traversed the same way (signed shoelace area).
    p = torch.cat([torch.zeros(20, 1, 2, dtype=F64), data["state"][..., :2]], dim=1)
    area = 0.5 * (p[:, :-1, 0] * p[:, 1:, 1] - p[:, 1:, 0] * p[:, :-1, 1]).sum(1)
    assert (torch.sign(area) == math.copysign(1.0, a)).all()
    # omega stays near a / 55.
    torch.testing.assert_close(
        data["state"][..., 4].mean(), torch.tensor(a / 55.0, dtype=F64), rtol=0.02, atol=0
    )


def test_speed_stays_near_55_in_the_code_variant():
    # Turning preserves the speed; only B u_t changes it: per step the velocity gets
    # N(0, (Ts * 0.01)^2 = 0.05^2) per coordinate, so after 50 steps the speed deviation
    # has std about 0.05 * sqrt(50) = 0.35. The reflection principle bounds
    # P(max_t |dev| > 2.0) per path by 4 P(N > 2.0 / 0.35) ~ 3e-8: 2.0 is a safe
    # tolerance for 20 paths, yet far below the deviations the paper-variant noise
    # (10x larger) or a non-rotating matrix would give.
    params = tracking_params("pretrain", "code")
    data = simulate_tracking(params, 20, 50, generator=_gen(1), dtype=F64)
    speed = torch.linalg.vector_norm(data["state"][..., 2:4], dim=-1)
    assert (speed - 55.0).abs().max().item() < 2.0
    assert (speed[:, -1] - 55.0).abs().mean().item() < 0.6


@pytest.mark.parametrize("variant", ["code", "paper"])
def test_noise_free_transition_is_a_rotation(variant):
    params = TrackingParams(a=5.0, variant=variant)
    ts = params.sampling_period
    v1, v2 = 30.0, -20.0
    omega_prev = 0.3  # deliberately not a / |v|: tells the two variants apart
    state = torch.tensor([[100.0, -50.0, v1, v2, omega_prev]], dtype=F64)
    out = tracking_transition(state, torch.zeros(1, 2, dtype=F64), torch.zeros(1, dtype=F64), params)[0]
    speed = math.hypot(v1, v2)
    omega_new = 5.0 / speed
    w = omega_prev if variant == "paper" else omega_new
    th = w * ts
    s, c = math.sin(th) / w, (1.0 - math.cos(th)) / w
    expected = [
        100.0 + s * v1 - c * v2,
        -50.0 - c * v1 + s * v2,
        math.cos(th) * v1 - math.sin(th) * v2,
        math.sin(th) * v1 + math.cos(th) * v2,
        omega_new,
    ]
    torch.testing.assert_close(out, torch.tensor(expected, dtype=F64), rtol=1e-12, atol=1e-12)
    assert math.hypot(out[2].item(), out[3].item()) == pytest.approx(speed, rel=1e-14)


def test_noise_free_trajectory_keeps_speed_and_turn_rate():
    params = TrackingParams(a=-5.0, variant="code")
    x = initial_state(params, 3, dtype=F64)
    zeros2, zeros = torch.zeros(3, 2, dtype=F64), torch.zeros(3, dtype=F64)
    angle0 = math.atan2(x[0, 3].item(), x[0, 2].item())
    for step in range(1, 101):
        x = tracking_transition(x, zeros2, zeros, params)
        angle = math.atan2(x[0, 3].item(), x[0, 2].item())
        expected = wrap_angle(torch.tensor(angle0 + step * (-5.0 / 55.0) * 5.0, dtype=F64)).item()
        assert angle == pytest.approx(expected, abs=1e-10)
    torch.testing.assert_close(torch.linalg.vector_norm(x[:, 2:4], dim=-1), torch.full((3,), 55.0, dtype=F64))
    torch.testing.assert_close(x[:, 4], torch.full((3,), -5.0 / 55.0, dtype=F64))


def test_noise_enters_through_the_gain():
    params = TrackingParams(a=5.0)
    x = initial_state(params, 1, dtype=F64)
    u = torch.tensor([[0.3, -0.2]], dtype=F64)
    du = torch.tensor([1e-3], dtype=F64)
    base = tracking_transition(x, torch.zeros_like(u), torch.zeros_like(du), params)
    noisy = tracking_transition(x, u, du, params)
    # Only the velocity noise differs at fixed omega in the paper variant.
    paper = TrackingParams(a=5.0, variant="paper")
    diff = tracking_transition(x, u, du, paper) - tracking_transition(x, torch.zeros_like(u), du, paper)
    torch.testing.assert_close(diff[0, :4], (noise_gain(5.0, dtype=F64) @ u[0]), rtol=1e-12, atol=1e-12)
    assert noisy[0, 4].item() == pytest.approx(base[0, 4].item() + 1e-3, abs=1e-15)


def test_turn_matrix_at_zero_is_constant_velocity_with_finite_gradient():
    ts = 5.0
    cv = torch.tensor([[1, 0, ts, 0], [0, 1, 0, ts], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=F64)
    torch.testing.assert_close(turn_matrix(torch.tensor(0.0, dtype=F64), ts), cv, rtol=0, atol=0)
    jac = torch.autograd.functional.jacobian(lambda w: turn_matrix(w, ts), torch.tensor(0.0, dtype=F64))
    # dA/domega at 0: d(sin(wT)/w) = 0, d((1-cos(wT))/w) = T^2/2, d cos = 0, d sin = T.
    expected = torch.tensor(
        [[0, 0, 0, -(ts**2) / 2], [0, 0, -(ts**2) / 2, 0], [0, 0, 0, -ts], [0, 0, ts, 0]], dtype=F64
    )
    torch.testing.assert_close(jac, expected, rtol=0, atol=1e-12)
    omega = torch.zeros(4, requires_grad=True)
    turn_matrix(omega, ts).sum().backward()
    assert torch.isfinite(omega.grad).all()
    assert torch.isfinite(turn_matrix(torch.tensor([1e-30, -1e-30, 1e-8]), ts)).all()


@pytest.mark.parametrize("omega", [0.0909, -0.0909, 1.9e-4, 2.1e-4, -1.9e-4, 1e-6, 2.0])
def test_turn_matrix_matches_the_closed_form(omega):
    ts = 5.0
    th = omega * ts
    s, c = math.sin(th) / omega, 2.0 * math.sin(th / 2.0) ** 2 / omega
    expected = torch.tensor(
        [
            [1, 0, s, -c],
            [0, 1, -c, s],
            [0, 0, math.cos(th), -math.sin(th)],
            [0, 0, math.sin(th), math.cos(th)],
        ],
        dtype=F64,
    )
    got = turn_matrix(torch.tensor(omega, dtype=F64), ts)
    torch.testing.assert_close(got, expected, rtol=1e-13, atol=1e-15)


def test_turn_matrix_is_batched():
    omega = torch.tensor([[0.0, 0.1], [-0.1, 0.2]], dtype=F64)
    batched = turn_matrix(omega, 5.0)
    assert batched.shape == (2, 2, 4, 4)
    torch.testing.assert_close(batched[1, 0], turn_matrix(omega[1, 0], 5.0))


def test_turn_move_equals_the_matrix_product_with_its_gradient():
    g = _gen(3)
    omega = torch.cat([torch.tensor([0.0, 1e-5, -1.9e-4, 0.0909, -2.0]), 0.2 * torch.randn(20, generator=g)])
    omega = omega.to(F64).requires_grad_()
    pos_vel = (50.0 * torch.randn(omega.shape[0], 4, generator=g)).to(F64).requires_grad_()
    direct = (turn_matrix(omega, 5.0) @ pos_vel[..., None]).squeeze(-1)
    moved = turn_move(omega, pos_vel, 5.0)
    torch.testing.assert_close(moved, direct, rtol=1e-13, atol=1e-10)
    weights = torch.randn(direct.shape, generator=g, dtype=F64)
    expected = torch.autograd.grad((direct * weights).sum(), (omega, pos_vel))
    got = torch.autograd.grad((moved * weights).sum(), (omega, pos_vel))
    for a, b in zip(got, expected):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-9)
    # omega broadcasts against the particles' leading shape
    shared = turn_move(torch.tensor([0.1], dtype=F64), pos_vel.detach(), 5.0)
    torch.testing.assert_close(
        shared, (turn_matrix(torch.tensor(0.1, dtype=F64), 5.0) @ pos_vel.detach().T).T
    )


def test_turn_move_rejects_a_state_without_four_entries():
    with pytest.raises(ValueError, match=r"pos_vel: expected shape \(\.\.\., 4\)"):
        turn_move(torch.zeros(3), torch.zeros(3, 5), 5.0)


def test_noise_gain():
    torch.testing.assert_close(
        noise_gain(2.0, dtype=F64),
        torch.tensor([[2.0, 0.0], [0.0, 2.0], [2.0, 0.0], [0.0, 2.0]], dtype=F64),
    )


def test_measurement_function_hand_example():
    params = TrackingParams()
    state = torch.tensor([5.0, 6.0, 1.0, 1.0, 0.1], dtype=F64)  # p - r = (3, 4), distance 5
    h = measurement_function(state, params)
    torch.testing.assert_close(h, torch.tensor([10 * math.log10(1 / 25), math.atan2(4, 3)], dtype=F64))
    other = TrackingParams(p0=10.0, beta=3.0, sensor=(-1.0, 0.0))
    state = torch.tensor([[-1.0, -2.0, 0.0, 0.0, 0.0]], dtype=F64)  # straight below: distance 2
    h = measurement_function(state, other)
    torch.testing.assert_close(h, torch.tensor([[10 * math.log10(10 / 8), -math.pi / 2]], dtype=F64))
    # Bearing from atan2 lies in (-pi, pi]: straight west of the sensor gives +pi.
    west = measurement_function(torch.tensor([-8.0, 2.0, 0.0, 0.0, 0.0], dtype=F64), params)
    assert west[1].item() == pytest.approx(math.pi)


def test_measurement_function_is_differentiable():
    state = torch.tensor([[300.0, -40.0, 1.0, 1.0, 0.1]], dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda s: measurement_function(s, TrackingParams()), (state,))
    nxt = torch.tensor([[0.1, -0.2]], dtype=F64, requires_grad=True)
    turn = torch.tensor([1e-3], dtype=F64, requires_grad=True)
    for variant in ("paper", "code"):
        p = TrackingParams(variant=variant)
        fn = lambda s, u, w, p=p: tracking_transition(s, u, w, p)  # noqa: E731
        assert torch.autograd.gradcheck(fn, (state, nxt, turn))


def test_wrap_angle_range():
    angles = torch.linspace(-100.0, 100.0, 100001, dtype=F64)
    wrapped = wrap_angle(angles)
    assert (wrapped > -math.pi).all() and (wrapped <= math.pi).all()
    turns = (angles - wrapped) / (2 * math.pi)
    torch.testing.assert_close(turns, turns.round(), rtol=0, atol=1e-9)
    exact = wrap_angle(torch.tensor([math.pi, -math.pi, 3 * math.pi, 0.0, -1e-20], dtype=F64))
    assert exact.tolist() == [math.pi, math.pi, math.pi, 0.0, -1e-20]
    small = wrap_angle(torch.tensor([-1e-7, 2 * math.pi - 1e-7]))
    assert (small > -math.pi).all() and (small <= math.pi).all()


def test_code_variant_observation_noise_has_the_stated_std():
    params = tracking_params("online", "code")
    data = simulate_tracking(params, 200, 100, generator=_gen(2), dtype=F64)
    resid = (data["observation"] - measurement_function(data["state"], params)).reshape(-1, 2)
    n = resid.shape[0]
    std = resid.std(0)
    # SE of a Gaussian sample std is sigma / sqrt(2 (n - 1)).
    se = CODE_STD / math.sqrt(2 * (n - 1))
    assert ((std - CODE_STD).abs() < 5 * se).all(), std
    assert (resid.mean(0).abs() < 5 * CODE_STD / math.sqrt(n)).all()
    corr = torch.corrcoef(resid.T)[0, 1]
    assert corr.abs() < 5 / math.sqrt(n)


def test_paper_variant_mixture_noise_moments():
    params = TrackingParams(variant="paper")
    n = 400_000
    v = params.sample_measurement_noise((n,), generator=_gen(3), dtype=F64)
    # Per coordinate: E v^2 = 0.7 * 4 + 0.3 * 25 = 10.3 and E v^4 = 3 (0.7 * 4^2 + 0.3 * 25^2).
    m2 = 0.7 * 4 + 0.3 * 25
    m4 = 3 * (0.7 * 4**2 + 0.3 * 25**2)
    se2 = math.sqrt((m4 - m2**2) / n)
    assert ((v**2).mean(0) - m2).abs().max().item() < 5 * se2
    # One component per 2-vector: E[v1^2 v2^2] = 0.7 * 4^2 + 0.3 * 25^2 = 198.7 (m2^2 = 106.09
    # if the coordinates chose their components independently).
    cross_mean = 0.7 * 4**2 + 0.3 * 25**2
    cross = (v[:, 0] ** 2 * v[:, 1] ** 2).mean().item()
    se_cross = math.sqrt((9 * (0.7 * 4**4 + 0.3 * 25**4) - cross_mean**2) / n)
    assert abs(cross - cross_mean) < 5 * se_cross
    assert 5 * se_cross < cross_mean - m2**2
    assert params.measurement_noise_std == pytest.approx(math.sqrt(m2))
    # Through the simulator as well.
    data = simulate_tracking(params, 100, 100, generator=_gen(4), dtype=F64)
    resid = (data["observation"] - measurement_function(data["state"], params)).reshape(-1, 2)
    k = resid.shape[0]
    assert ((resid**2).mean(0) - m2).abs().max().item() < 5 * math.sqrt((m4 - m2**2) / k)


@pytest.mark.parametrize(("variant", "half_width"), [("code", 3.0), ("paper", 40.0)])
def test_measurement_noise_log_prob_integrates_to_one(variant, half_width):
    params = TrackingParams(variant=variant)
    grid = torch.linspace(-half_width, half_width, 1201, dtype=F64)
    step = (grid[1] - grid[0]).item()
    r = torch.stack(torch.meshgrid(grid, grid, indexing="ij"), dim=-1)
    total = params.measurement_noise_log_prob(r).exp().sum().item() * step**2
    assert total == pytest.approx(1.0, abs=1e-4)


def test_measurement_noise_log_prob_matches_torch_distributions():
    r = torch.randn(50, 3, 2, generator=_gen(5), dtype=F64) * 3
    code = TrackingParams(variant="code")
    ref = D.Normal(torch.zeros((), dtype=F64), torch.tensor(CODE_STD, dtype=F64)).log_prob(r).sum(-1)
    torch.testing.assert_close(code.measurement_noise_log_prob(r), ref)
    paper = TrackingParams(variant="paper")
    scales = torch.tensor([[2.0, 2.0], [5.0, 5.0]], dtype=F64)
    mix = D.MixtureSameFamily(
        D.Categorical(probs=torch.tensor([0.7, 0.3], dtype=F64)),
        D.Independent(D.Normal(torch.zeros(2, 2, dtype=F64), scales), 1),
    )
    torch.testing.assert_close(paper.measurement_noise_log_prob(r), mix.log_prob(r))


def test_parameters_by_variant():
    code, paper = TrackingParams(), TrackingParams(variant="paper")
    assert (code.velocity_noise_std, code.turn_noise_std) == (0.01, 1e-4)
    assert paper.velocity_noise_std == pytest.approx(math.sqrt(1e-2))
    assert paper.turn_noise_std == pytest.approx(math.sqrt(1e-4))
    assert code.measurement_mixture_stds[0] == pytest.approx(CODE_STD)
    assert tracking_params("pretrain").a == 5.0 and tracking_params("online").a == -5.0
    x0 = initial_state(code, 4, dtype=F64)
    torch.testing.assert_close(
        x0, torch.tensor([[0.0, 0.0, 55 / math.sqrt(2), 55 / math.sqrt(2), 5.0 / 55.0]] * 4, dtype=F64)
    )


def test_simulator_shapes_reproducibility_and_precision():
    params = tracking_params("pretrain", "code")
    a = simulate_tracking(params, 4, 30, generator=_gen(0))
    b = simulate_tracking(params, 4, 30, generator=_gen(0))
    c = simulate_tracking(params, 4, 30, generator=_gen(1))
    d = simulate_tracking(params, 4, 30, generator=_gen(0), dtype=F64)
    assert a.batch_size == torch.Size([4, 30])
    assert a["state"].shape == (4, 30, 5) and a["observation"].shape == (4, 30, 2)
    assert a["state"].dtype == torch.float32
    assert torch.equal(a["state"], b["state"]) and torch.equal(a["observation"], b["observation"])
    assert not torch.equal(a["observation"], c["observation"])
    # Simulated in float64 and cast at the end.
    assert torch.equal(a["state"], d["state"].float())
    assert torch.equal(a["observation"], d["observation"].float())


def test_experiment_sized_data_is_finite():
    pre = simulate_tracking(tracking_params("pretrain"), 500, 50, generator=_gen(0))
    online = simulate_tracking(tracking_params("online"), 1, 5000, generator=_gen(0))
    for td in (pre, online):
        assert torch.isfinite(td["state"]).all() and torch.isfinite(td["observation"]).all()
        assert td["state"][..., :2].abs().max() < 5e3
    assert (online["observation"][..., 1].abs() <= math.pi + 1.0).all()


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match=r"variant: expected one of \('paper', 'code'\), got 'x'"):
        TrackingParams(variant="x")
    with pytest.raises(ValueError, match=r"sampling_period: expected a positive float, got 0\.0"):
        TrackingParams(sampling_period=0.0)
    with pytest.raises(ValueError, match="initial_velocity: expected a non-zero velocity"):
        TrackingParams(initial_velocity=(0.0, 0.0))
    with pytest.raises(ValueError, match="sensor: expected a pair of finite floats"):
        TrackingParams(sensor=(1.0, 2.0, 3.0))
    with pytest.raises(ValueError, match=r"stage: expected one of \('pretrain', 'online'\), got 'test'"):
        tracking_params("test")
    p = TrackingParams()
    with pytest.raises(ValueError, match=r"state: expected shape \(\.\.\., 5\), got \(3, 4\)"):
        tracking_transition(torch.zeros(3, 4), torch.zeros(3, 2), torch.zeros(3), p)
    with pytest.raises(ValueError, match=r"velocity_noise: expected shape \(\.\.\., 2\), got \(3, 3\)"):
        tracking_transition(torch.zeros(3, 5), torch.zeros(3, 3), torch.zeros(3), p)
    with pytest.raises(ValueError, match="expected broadcastable leading shapes"):
        tracking_transition(torch.zeros(3, 5), torch.zeros(3, 2), torch.zeros(4), p)
    with pytest.raises(ValueError, match=r"residual: expected shape \(\.\.\., 2\), got \(4, 3\)"):
        p.measurement_noise_log_prob(torch.zeros(4, 3))
    with pytest.raises(ValueError, match=r"state: expected shape \(\.\.\., 5\), got \(3,\)"):
        measurement_function(torch.zeros(3), p)
    with pytest.raises(ValueError, match="batch_size: expected a positive int, got 0"):
        simulate_tracking(p, 0, 10)
    with pytest.raises(ValueError, match="num_steps: expected a positive int, got 0"):
        simulate_tracking(p, 1, 0)
    with pytest.raises(ValueError, match="params: expected TrackingParams"):
        simulate_tracking("params", 1, 1)


def test_observation_inversion_recovers_noise_free_states() -> None:
    """Noise-free observations invert to the positions exactly, and the chord velocity of a
    straight, constant-velocity path is its velocity."""
    params = TrackingParams()
    steps = torch.arange(6.0)[:, None]
    position = torch.tensor([30.0, -40.0]) + steps * params.sampling_period * torch.tensor([3.0, 2.0])
    velocity = torch.tensor([3.0, 2.0]).expand(6, 2)
    state = torch.cat([position, velocity, torch.zeros(6, 1)], -1)
    inverted = invert_observations(measurement_function(state, params), params, torch.tensor([3.0, 2.0]))
    torch.testing.assert_close(inverted, state, rtol=1e-4, atol=1e-3)
    with pytest.raises(ValueError, match=r"observations: expected shape \(\.\.\., T, 2\)"):
        invert_observations(torch.zeros(4, 3), params)
