"""Tests of the torchrl environment and policy wrappers (:mod:`oldpf_td.envs`)."""

from __future__ import annotations

import warnings

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import Compose, InitTracker, TransformedEnv
from torchrl.envs.utils import check_env_specs

from oldpf_td.data.lgssm import lgssm_params, simulate_lgssm
from oldpf_td.envs import ParticleFilterPolicy, StreamEnv
from oldpf_td.experiments.tasks.tracking.simulator import simulate_tracking, tracking_params
from oldpf_td.modules.filter import build_filter
from oldpf_td.modules.linear_gaussian import known_linear_gaussian

with warnings.catch_warnings():
    # Only the four import-time DeprecationWarnings of torchrl.collectors (WeightUpdaterBase subclasses).
    warnings.filterwarnings(
        "ignore", message=r"Creating \w+ which inherits from WeightUpdaterBase", category=DeprecationWarning
    )
    from torchrl.collectors import Collector

B, T, N, D = 3, 8, 64, 2


@pytest.fixture
def setting():
    params = lgssm_params(D)
    dynamics, measurement, prior = known_linear_gaussian(params)
    pf = build_filter(dynamics=dynamics, measurement=measurement, prior=prior, num_particles=N)
    stream = simulate_lgssm(params, B, T, generator=torch.Generator().manual_seed(0))
    policy = ParticleFilterPolicy(pf)
    env = TransformedEnv(StreamEnv(stream), Compose(InitTracker(), policy.make_tensordict_primer()))
    return pf, stream, policy, env


def test_check_env_specs_with_state():
    stream = simulate_lgssm(lgssm_params(D), B, T, generator=torch.Generator().manual_seed(0))
    env = StreamEnv(stream)
    assert env.has_state
    assert set(env.observation_spec.keys()) == {"observation", "state", "time"}
    check_env_specs(env, seed=0)


def test_check_env_specs_without_state_and_with_transforms(setting):
    _, stream, policy, _ = setting
    env = StreamEnv(stream.exclude("state"), start=2)
    assert not env.has_state
    assert "state" not in env.observation_spec.keys()
    check_env_specs(env, seed=0)
    check_env_specs(TransformedEnv(env, Compose(InitTracker(), policy.make_tensordict_primer())), seed=0)


def test_tracking_stream_specs():
    stream = simulate_tracking(tracking_params(), 2, 5, generator=torch.Generator().manual_seed(1))
    env = StreamEnv(stream)
    assert env.observation_spec["observation"].shape == (2, stream["observation"].shape[-1])
    check_env_specs(env, seed=0)


def test_env_replays_stream_and_ends():
    stream = simulate_lgssm(lgssm_params(D), B, T, generator=torch.Generator().manual_seed(0))
    rollout = StreamEnv(stream).rollout(T + 5)  # stops at the end of the stream
    assert rollout.batch_size == (B, T)
    torch.testing.assert_close(rollout["observation"], stream["observation"], rtol=0, atol=0)
    torch.testing.assert_close(rollout["state"], stream["state"], rtol=0, atol=0)
    torch.testing.assert_close(rollout["next", "observation"][:, :-1], stream["observation"][:, 1:])
    done = rollout["next", "done"].squeeze(-1)
    assert done[:, -1].all() and not done[:, :-1].any()
    assert rollout["next", "terminated"].squeeze(-1)[:, -1].all()
    assert (rollout["next", "reward"] == 0).all()
    assert rollout["time"][0, :, 0].tolist() == list(range(T))


def test_env_start_and_partial_reset():
    stream = simulate_lgssm(lgssm_params(D), B, T, generator=torch.Generator().manual_seed(0))
    env = StreamEnv(stream, start=3)
    td = env.reset()
    assert (td["time"] == 3).all()
    for _ in range(2):
        td = env.step(env.rand_action(td))["next"]
    assert td["time"].squeeze(-1).tolist() == [5, 5, 5]
    td.set("_reset", torch.tensor([[True], [False], [True]]))
    td = env.reset(td)
    assert td["time"].squeeze(-1).tolist() == [3, 5, 3]
    torch.testing.assert_close(td["observation"][1], stream["observation"][1, 5])
    td = env.step(env.rand_action(td))["next"]
    assert td["time"].squeeze(-1).tolist() == [4, 6, 4]
    torch.testing.assert_close(td["observation"][:, 0], stream["observation"][[0, 1, 2], [4, 6, 4]][:, 0])


def test_rollout_matches_direct_filter_exactly(setting):
    pf, stream, policy, env = setting
    torch.manual_seed(123)
    with torch.no_grad():
        rollout = env.rollout(T, policy)
    torch.manual_seed(123)
    with torch.no_grad():
        outputs, final = pf.filter(stream)
    assert rollout.batch_size == (B, T)
    for key in ("estimate", "ess", "log_evidence", "resampled", "degenerate"):
        assert torch.equal(rollout[key], outputs[key]), key
    last = policy.particles(rollout[:, -1], next_state=True)
    assert torch.equal(last["x"], final["x"]) and torch.equal(last["log_weight"], final["log_weight"])


def test_missing_observations_match_direct_filter(setting):
    pf, stream, policy, env = setting
    stream = stream.clone()
    stream["observation"][1, 2] = float("nan")
    stream["observation"][:, 5] = float("nan")
    env = TransformedEnv(StreamEnv(stream), Compose(InitTracker(), policy.make_tensordict_primer()))
    torch.manual_seed(7)
    with torch.no_grad():
        rollout = env.rollout(T, policy)
    torch.manual_seed(7)
    with torch.no_grad():
        outputs, _ = pf.filter(stream)
    assert torch.equal(rollout["estimate"], outputs["estimate"])
    assert torch.isfinite(rollout["estimate"]).all()


def test_is_init_draws_from_prior_and_state_is_carried(setting):
    pf, _, policy, env = setting
    torch.manual_seed(5)
    expected = pf.init_particles(B)
    torch.manual_seed(5)
    with torch.no_grad():
        rollout = env.rollout(T, policy)
    assert rollout["is_init"][:, 0].all() and not rollout["is_init"][:, 1:].any()
    # The step-0 input is the prior draw (the primer's zeros are replaced), recorded at the root.
    assert torch.equal(rollout["particles", "x"][:, 0], expected["x"])
    assert torch.equal(rollout["particles", "log_weight"][:, 0], expected["log_weight"])
    assert rollout["particles", "x"][:, 0].abs().sum() > 0
    # Carried: the input state at t + 1 is the output state at t.
    for key in ("x", "log_weight"):
        assert torch.equal(rollout["particles", key][:, 1:], rollout["next", "particles", key][:, :-1])
    # The filter moved the particles within a step.
    assert not torch.equal(rollout["next", "particles", "x"][:, 0], rollout["particles", "x"][:, 0])


def test_partial_is_init_resets_only_those_rows(setting):
    pf, _, policy, env = setting
    td = env.reset()
    carried = torch.full((B, N, D), 2.0)
    td.set(("particles", "x"), carried)
    td.set(("particles", "log_weight"), torch.full((B, N), -torch.log(torch.tensor(float(N)))))
    td.set("is_init", torch.tensor([[False], [True], [False]]))
    torch.manual_seed(11)
    fresh = pf.init_particles(B)
    torch.manual_seed(11)
    with torch.no_grad():
        out = policy(td)
    x = out["particles", "x"]
    assert torch.equal(x[0], carried[0]) and torch.equal(x[2], carried[2])
    assert torch.equal(x[1], fresh["x"][1])
    assert out["next", "particles", "x"].shape == (B, N, D)
    assert out["action"].shape == (B, 1) and (out["action"] == 0).all()


def test_policy_needs_init_tracker_and_primer(setting):
    _, stream, policy, _ = setting
    with pytest.raises(KeyError, match="InitTracker"):
        policy(TransformedEnv(StreamEnv(stream), policy.make_tensordict_primer()).reset())
    with pytest.raises(KeyError, match="make_tensordict_primer"):
        policy(TransformedEnv(StreamEnv(stream), InitTracker()).reset())


def test_primer_and_spec_shapes(setting):
    _, _, policy, env = setting
    primer = policy.make_tensordict_primer()
    assert primer.primers["particles", "x"].shape == (N, D)
    assert primer.primers["particles", "log_weight"].shape == (N,)
    assert env.observation_spec["particles", "x"].shape == (B, N, D)
    spec = policy.spec
    assert spec["estimate"].shape == (D,)
    assert spec["next", "particles", "x"].shape == (N, D)
    assert set(policy.out_keys) <= set(spec.keys(True, True))


def test_collector_end_to_end(setting):
    pf, stream, policy, env = setting
    torch.manual_seed(9)
    collector = Collector(env, policy, frames_per_batch=B * 4, total_frames=2 * B * T)
    batches = [batch.clone() for batch in collector]
    collector.shutdown()
    data = torch.cat(batches, 1)
    assert all(batch.batch_size == (B, 4) for batch in batches) and len(batches) == 2 * T // 4
    assert torch.isfinite(data["estimate"]).all()
    # Two passes over the stream, in order; the second one starts from a fresh prior draw.
    assert data["time"][:, :, 0].tolist() == [list(range(T)) * 2] * B
    torch.testing.assert_close(data["observation"][:, :T], stream["observation"], rtol=0, atol=0)
    assert data["is_init"][:, [0, T], 0].all() and data["is_init"].sum() == 2 * B
    # Same random draws in the same order as the direct pass.
    torch.manual_seed(9)
    with torch.no_grad():
        first, _ = pf.filter(stream)
        second, _ = pf.filter(stream)
    assert torch.equal(data["estimate"], torch.cat([first["estimate"], second["estimate"]], 1))
    # The learning hand-off: a second pass over a collected window, from the particle state the
    # collector recorded at its start, with the same random draws, reproduces it (with gradients).
    torch.manual_seed(9)
    pf.init_particles(B)  # the collector's prior draw at t = 0
    window = batches[0]
    outputs, _ = pf.filter(window.select("observation"), policy.particles(window[:, 0]))
    assert torch.equal(outputs["estimate"], window["estimate"])


@pytest.mark.parametrize(
    ("stream", "match"),
    [
        (TensorDict({"state": torch.zeros(2, 4, 1)}, [2, 4]), "missing key 'observation'"),
        (TensorDict({"observation": torch.zeros(2, 1)}, [2]), r"batch size \[B, T\].*\[2\]"),
        (
            TensorDict({"observation": torch.zeros(2, 4, 3, 1)}, [2, 4, 3]),
            r"batch size \[B, T\].*\[2, 4, 3\]",
        ),
        (TensorDict({"observation": torch.zeros(2, 4)}, [2, 4]), r"'observation'.*shape \(B, T, d\)"),
        (TensorDict({"observation": torch.zeros(2, 0, 1)}, [2, 0]), "T >= 1"),
        ({"observation": torch.zeros(2, 4, 1)}, "expected a TensorDict"),
    ],
)
def test_bad_streams(stream, match):
    with pytest.raises(ValueError, match=match):
        StreamEnv(stream)


def test_bad_start():
    with pytest.raises(ValueError, match="start"):
        StreamEnv(TensorDict({"observation": torch.zeros(2, 4, 1)}, [2, 4]), start=4)
