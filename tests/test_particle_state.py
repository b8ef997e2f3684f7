"""The particle state as a key of the data: ``pf(tensordict)``, the keyed state in windows,
losses and env rollouts, checked against the tuple form and brute-force prefix reruns."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.envs import Compose, InitTracker, TransformedEnv

from oldpf_td.data.lgssm import lgssm_params
from oldpf_td.envs import ParticleFilterPolicy, StreamEnv
from oldpf_td.modules.filter import ParticleFilter, build_filter
from oldpf_td.modules.learned_linear_gaussian import learned_linear_gaussian
from oldpf_td.modules.linear_gaussian import identity_measurement, random_walk_dynamics
from oldpf_td.modules.particle_state import NEXT_PARTICLES_KEY, particles_at, with_particles
from oldpf_td.modules.priors import GaussianPrior
from oldpf_td.objectives import OnlineELBOLoss

B, L, N, D = 2, 6, 16, 2


def _filter(fused: bool | None, learned: bool = False) -> ParticleFilter:
    dynamics, measurement = (
        learned_linear_gaussian(lgssm_params(D))
        if learned
        else (random_walk_dynamics(D), identity_measurement(D))
    )
    pf = build_filter(
        dynamics=dynamics,
        measurement=measurement,
        prior=GaussianPrior(torch.zeros(D), torch.eye(D)),
        num_particles=N,
        ess_threshold=0.5,
    )
    pf.fused = fused
    return pf


def _stream(length: int = L) -> TensorDict:
    y = torch.randn(B, length, D, generator=torch.Generator().manual_seed(1)).cumsum(1)
    return TensorDict({"observation": y}, [B, length])


def _seeded(seed: int = 3) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


@pytest.mark.parametrize("fused", [None, False])
@pytest.mark.parametrize("grad", [False, True])
def test_the_tensordict_form_writes_what_the_tuple_form_returns(fused: bool | None, grad: bool) -> None:
    pf = _filter(fused)
    with torch.set_grad_enabled(grad):
        outputs, last = pf.filter(_stream(), generator=_seeded())
        out = pf(_stream(), generator=_seeded())
    for key in outputs.keys():
        assert torch.equal(out[key], outputs[key]), key
    carried = particles_at(out, -1, NEXT_PARTICLES_KEY)
    assert torch.equal(carried["x"], last["x"]) and torch.equal(carried["log_weight"], last["log_weight"])
    assert out["particles", "x"].shape == (B, L, N, D)  # the prior's draw, written at the root


@pytest.mark.parametrize("fused", [None, False])
def test_each_next_cloud_is_the_cloud_after_that_many_steps(fused: bool | None) -> None:
    """``("next", "particles")[:, t]`` against a rerun of the first ``t + 1`` steps alone."""
    pf = _filter(fused)
    stream = _stream()
    start = pf.init_particles(B)
    with torch.no_grad():
        out = pf(with_particles(stream.clone(), start), generator=_seeded())
        for t in range(L):
            _, prefix_last = pf.filter(stream[:, : t + 1], start, generator=_seeded())
            step = particles_at(out, t, NEXT_PARTICLES_KEY)
            assert torch.equal(step["x"], prefix_last["x"]), t
            assert torch.equal(step["log_weight"], prefix_last["log_weight"]), t


def test_a_labelled_step_leaves_the_cloud_at_its_label() -> None:
    pf = _filter(None)
    labels = torch.full((B, L, D), float("nan"))
    labels[:, 2] = torch.tensor([1.5, -0.5])
    with torch.no_grad():
        out = pf(_stream(), generator=_seeded(), labels=labels)
    after = particles_at(out, 2, NEXT_PARTICLES_KEY)
    assert torch.equal(after["x"], labels[:, 2, None].expand(B, N, D))
    assert torch.allclose(after["log_weight"], torch.full((B, N), -torch.log(torch.tensor(float(N)))))


def test_windows_chained_through_the_keyed_state_are_one_window() -> None:
    pf = _filter(None)
    stream = _stream()
    generator = _seeded()
    with torch.no_grad():
        whole, whole_last = pf.filter(stream, generator=_seeded())
        first = pf(stream[:, :4].clone(), generator=generator)
        second = pf(
            with_particles(stream[:, 4:].clone(), particles_at(first, -1, NEXT_PARTICLES_KEY)),
            generator=generator,
        )
    assert torch.equal(torch.cat([first["estimate"], second["estimate"]], 1), whole["estimate"])
    assert torch.equal(particles_at(second, -1, NEXT_PARTICLES_KEY)["x"], whole_last["x"])


def test_set_keys_renames_what_is_read_and_written() -> None:
    pf = _filter(None).set_keys(observation="y", particles=("filter", "cloud"), ess=("filter", "ess"))
    stream = TensorDict({"y": _stream()["observation"]}, [B, L])
    with torch.no_grad():
        outputs, _ = _filter(None).filter(_stream(), generator=_seeded())
        out = pf(stream, generator=_seeded())
    assert torch.equal(out["filter", "ess"], outputs["ess"]) and "ess" not in out.keys()
    assert out["next", "filter", "cloud", "x"].shape == (B, L, N, D)
    with pytest.raises(KeyError, match=r"unknown \['particle'\]"):
        pf.set_keys(particle="p")
    with pytest.raises(KeyError, match="missing key 'y'"):
        pf(_stream())


def test_bad_states_are_refused_by_name() -> None:
    pf = _filter(None)
    with pytest.raises(KeyError, match="no particle state under 'cloud'"):
        particles_at(_stream(), 0, "cloud")
    with pytest.raises(ValueError, match=r"expected batch size \[2, N\].*got \[3, 16\]"):
        with_particles(_stream(), pf.init_particles(3))
    with pytest.raises(ValueError, match=r"batch size \[B, N\], got \[2\]"):
        with_particles(_stream(), TensorDict({"x": torch.zeros(2, 3, 2)}, [2]))


def test_a_loss_takes_the_window_holding_its_state() -> None:
    """``loss(with_particles(window, cloud))`` is ``loss(window, cloud)``: value and gradient."""
    pf = _filter(None, learned=True)
    loss = OnlineELBOLoss(pf)
    cloud = pf.init_particles(B)

    def value_and_grad(*args) -> tuple[torch.Tensor, list[torch.Tensor]]:
        pf.zero_grad()
        value = loss(*args, generator=_seeded())["loss_elbo"]
        value.backward()
        return value.detach(), [p.grad.clone() for p in pf.parameters() if p.grad is not None]

    plain, plain_grads = value_and_grad(_stream(), cloud)
    keyed, keyed_grads = value_and_grad(with_particles(_stream(), cloud))
    assert torch.equal(plain, keyed) and plain_grads
    assert all(torch.equal(a, b) for a, b in zip(plain_grads, keyed_grads, strict=True))
    with pytest.raises(ValueError, match="particles given twice"):
        loss(with_particles(_stream(), cloud), cloud)
    loss.set_keys(particles="cloud")  # the loss's accepted keys: read where it is told
    renamed, _ = value_and_grad(with_particles(_stream(), cloud, "cloud"))
    assert torch.equal(renamed, plain)


def test_a_rollout_is_a_window_the_filter_reruns() -> None:
    """An env rollout (no gradient) holds the keyed state; ``pf(rollout)`` with gradients,
    from its first step's cloud, gives the rollout's estimates."""
    pf = _filter(None, learned=True)
    policy = ParticleFilterPolicy(pf)
    env = TransformedEnv(StreamEnv(_stream()), Compose(InitTracker(), policy.make_tensordict_primer()))
    torch.manual_seed(0)
    with torch.no_grad():
        rollout = env.rollout(L, policy)
    torch.manual_seed(0)
    pf.init_particles(B)  # the draw the rollout's reset made, so the rest are the same draws
    rerun = pf(rollout.select("observation", "particles").clone())
    assert torch.equal(rerun["estimate"].detach(), rollout["estimate"])
    assert torch.equal(rerun["next", "particles", "x"].detach(), rollout["next", "particles", "x"])
    assert rerun["estimate"].requires_grad


def test_the_filter_composes_into_a_tensordict_sequential() -> None:
    """A filter is a TensorDict module: a head reading its estimate runs after it."""
    pf = _filter(None)
    head = TensorDictModule(
        lambda estimate: estimate.norm(dim=-1), in_keys=["estimate"], out_keys=["distance"]
    )
    assert pf.in_keys == ["observation", "particles"] and ("next", "particles") in pf.out_keys
    with torch.no_grad():
        torch.manual_seed(4)
        out = TensorDictSequential(pf, head)(_stream())
        torch.manual_seed(4)
        outputs, _ = pf.filter(_stream())
    assert torch.equal(out["distance"], outputs["estimate"].norm(dim=-1))
