"""Tests of the training loops (oldpf_td.offline): pre-training and online learning.

- Online ELBO learning on a linear Gaussian model whose emission shifts from 0.5 I
  (pre-training) to 2 I (online) moves the learnable transition and emission
  matrices toward the online ones and beats the frozen filter.
- The three methods run end to end through ``OnlineLearner``; its argument checks,
  ``steps_per_window``, gradient clipping and the non-finite guard.
- A checkpointed run resumed in a fresh process state equals the uninterrupted run
  bit for bit (CPU), for ``ol_dpf`` and ``oracle``.
- Pre-training lowers the supervised loss, and ensemble members train independently.
"""

from __future__ import annotations

import inspect
import math

import pytest
import torch
from tensordict import TensorDict

from oldpf_td.addons.anchor import ParameterAnchor
from oldpf_td.addons.best_members import BestMembers
from oldpf_td.addons.gate import EvidenceGate
from oldpf_td.addons.replay import PretrainReplay, SupervisedReplay
from oldpf_td.checkpoints import read_checkpoint
from oldpf_td.data.lgssm import lgssm_params, simulate_lgssm
from oldpf_td.data.normalisation import RunningObservationNorm
from oldpf_td.data.windows import RollingWindows
from oldpf_td.methods import method_names
from oldpf_td.modules.dynamics import FlowDynamics
from oldpf_td.modules.filter import ParticleFilter, build_filter
from oldpf_td.modules.linear_gaussian import LGSSMParams
from oldpf_td.modules.maps import LinearMap
from oldpf_td.modules.measurement import GaussianMeasurement
from oldpf_td.modules.nfdpf import nf_dpf
from oldpf_td.modules.noise import DiagonalGaussianNoise
from oldpf_td.modules.priors import GaussianPrior
from oldpf_td.objectives import OnlineELBOLoss, SupervisedLoss
from oldpf_td.offline import pretrain
from oldpf_td.online import AfterEachStep, LearningOptions, OnlineLearner, Recording
from oldpf_td.optim import NonFiniteError, make_optimizer

D = 2


# --- a linear Gaussian model with learnable transition and emission ----------------------------

A_TRUE = torch.diag(torch.tensor([0.8, 0.4]))  # distinct eigenvalues: (A, C) locally identifiable
C_PRE, C_ONLINE = 0.5 * torch.eye(D), 2.0 * torch.eye(D)
OBS_VAR = 1.0


def _linear_filter(seed: int, num_particles: int = 64, C: torch.Tensor = C_PRE) -> ParticleFilter:
    """Bootstrap filter: ``x_t = A x_{t-1} + N(0, I)``, ``y_t = C x_t + N(0, OBS_VAR I)``; A, C learn."""
    torch.manual_seed(seed)
    dynamics = FlowDynamics(
        D, LinearMap(D, D, weight=A_TRUE, learnable=True), DiagonalGaussianNoise(D, 1.0, learnable=False)
    )
    measurement = GaussianMeasurement(
        D,
        D,
        LinearMap(D, D, weight=C, learnable=True),
        DiagonalGaussianNoise(D, OBS_VAR**0.5, learnable=False),
    )
    prior = GaussianPrior(torch.zeros(D), torch.eye(D))
    return build_filter(dynamics=dynamics, measurement=measurement, prior=prior, num_particles=num_particles)


def _linear_params(C: torch.Tensor = C_ONLINE) -> LGSSMParams:
    return LGSSMParams(A_TRUE, torch.eye(D), C, OBS_VAR * torch.eye(D), torch.zeros(D), torch.eye(D))


def _theta(pf: ParticleFilter) -> torch.Tensor:
    """The learnable (A, C), flattened."""
    A = pf.step.module["propose"].dynamics.mean_map.layer.weight
    C = pf.step.module["likelihood"].measurement.mean_map.layer.weight
    return torch.cat([A.detach().flatten(), C.detach().flatten()])


def _adam(pf: ParticleFilter, lr: float = 0.05) -> torch.optim.Optimizer:
    return make_optimizer(pf.parameters(), "adam", lr=lr)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_online_elbo_learns_the_shifted_emission(seed: int) -> None:
    """4 streams x 400 steps, L=10, N=64, Adam lr 0.05 (40 updates): the distance of
    (A, C) to the online values must at least halve (observed ratios 0.20-0.28 on these
    seeds, at most 0.44 over 8 seeds) and the second-half RMSE must drop by a quarter
    against the frozen filter (observed about 0.45x)."""
    steps = 400
    stream = simulate_lgssm(_linear_params(), 4, steps, generator=torch.Generator().manual_seed(100 + seed))
    theta_online = torch.cat([A_TRUE.flatten(), C_ONLINE.flatten()])
    errors = {}
    for method in ("pretrained", "ol_dpf"):
        pf = _linear_filter(seed)
        theta_start = _theta(pf)
        optimizer = None if method == "pretrained" else _adam(pf)
        torch.manual_seed(seed + 1)
        result = OnlineLearner(pf, method, optimizer, window_length=10).run(stream)
        assert torch.isfinite(result.errors).all()
        errors[method] = result.errors[:, steps // 2 :].mean().item()
        theta_end = _theta(pf)
    start = (theta_start - theta_online).norm().item()
    end = (theta_end - theta_online).norm().item()
    assert start == pytest.approx(1.5 * math.sqrt(2))
    assert end < 0.5 * start, f"parameters moved from distance {start:.3f} to {end:.3f}; theta {theta_end}"
    assert errors["ol_dpf"] < 0.75 * errors["pretrained"], errors


# --- the three methods end to end ----------------------------------------------------------------


class _RecordingLogger:
    """A stand-in for a torchrl logger: records ``log_scalar`` calls."""

    def __init__(self, on_log=None) -> None:
        self.calls: list[tuple[str, float, int]] = []
        self.on_log = on_log

    def log_scalar(self, name: str, value: float, step: int | None = None) -> None:
        self.calls.append((name, value, step))
        if self.on_log is not None:
            self.on_log(name, step)


def _nf_filter(seed: int = 0, ensemble_size: int | None = None, num_particles: int = 16) -> ParticleFilter:
    torch.manual_seed(seed)
    prior = GaussianPrior(torch.zeros(D), torch.eye(D))
    return nf_dpf(D, D, prior, num_particles=num_particles, hidden=(8,), ensemble_size=ensemble_size)


def _short_stream(batch: int = 2, steps: int = 25, seed: int = 3) -> TensorDict:
    params = lgssm_params(D, "pretrain", "paper")
    return simulate_lgssm(params, batch, steps, generator=torch.Generator().manual_seed(seed))


def _state(pf: ParticleFilter) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in pf.state_dict().items()}


@pytest.mark.parametrize("method", method_names())  # the built-in ones at collection
def test_methods_run_end_to_end(method: str) -> None:
    stream = _short_stream()
    pf = _nf_filter()
    before = _state(pf)
    optimizer = None if method == "pretrained" else _adam(pf, 0.01)
    draws = [PretrainReplay(_short_stream(batch=3, seed=5), weight=1.0)] if method == "replay" else []
    plugins = [SupervisedReplay(d) for d in draws]
    logger = _RecordingLogger()
    torch.manual_seed(1)
    options = {"label_scale": 1.0} if method == "semi" else None  # semi: the stream's 'state' as labels
    learner = OnlineLearner(
        pf,
        method,
        optimizer,
        window_length=10,
        options=LearningOptions(loss_options=options),
        records=Recording(logger=logger),
        plugins=plugins,
    )
    result = learner.run(stream)
    assert result.errors.shape == (2, 25)
    assert torch.isfinite(result.errors).all() and (result.errors >= 0).all()
    assert len(result.metrics) == 3  # windows of 10, 10 and 5 steps
    for metrics in result.metrics:
        assert {"ess", "resampling_rate", "log_evidence", "loss", "grad_norm", "rmse", "wall_time"} <= set(
            metrics
        )
        assert all(math.isfinite(v) for v in metrics.values()), metrics
    # the per-window RMSE is the mean of that window's per-step errors
    assert result.metrics[2]["rmse"] == pytest.approx(result.errors[:, 20:].mean().item(), rel=1e-6)
    assert result.particles.batch_size == torch.Size([2, 16])
    assert not result.particles["x"].requires_grad
    assert result.wall_time > 0
    changed = [k for k, v in _state(pf).items() if not torch.equal(v, before[k])]
    if method == "pretrained":
        assert not changed
        assert all(m["grad_norm"] == 0.0 for m in result.metrics)
    else:
        assert changed
        assert all(m["grad_norm"] > 0.0 for m in result.metrics)
    logged = {name for name, _, _ in logger.calls}
    assert f"{method}/rmse" in logged and f"{method}/loss" in logged
    assert sorted({step for _, _, step in logger.calls}) == [0, 1, 2]


def test_ol_dpf_runs_without_ground_truth() -> None:
    pf = _nf_filter()
    stream = _short_stream().exclude("state")
    result = OnlineLearner(pf, "ol_dpf", _adam(pf, 0.01), window_length=10).run(stream)
    assert result.errors.numel() == 0
    assert len(result.metrics) == 3 and "rmse" not in result.metrics[0]


def test_oracle_without_state_raises_key_error() -> None:
    pf = _nf_filter()
    learner = OnlineLearner(pf, "oracle", _adam(pf), window_length=10)
    with pytest.raises(KeyError, match="'state'"):
        learner.run(_short_stream().exclude("state"))


def test_stream_shorter_than_a_window_raises() -> None:
    pf = _nf_filter()
    learner = OnlineLearner(pf, "ol_dpf", _adam(pf), window_length=10)
    with pytest.raises(ValueError, match="shorter than one window"):
        learner.run(_short_stream(steps=9))
    with pytest.raises(ValueError, match=r"\[B, T\]"):
        learner.run(_short_stream()[:, 0])


def test_learner_argument_checks() -> None:
    pf = _nf_filter()
    with pytest.raises(ValueError, match="unknown method"):
        OnlineLearner(pf, "dpf")
    with pytest.raises(ValueError, match="needs an optimizer"):
        OnlineLearner(pf, "ol_dpf")
    with pytest.raises(ValueError, match="window_length"):
        OnlineLearner(pf, "ol_dpf", _adam(pf), window_length=0)
    with pytest.raises(ValueError, match="steps_per_window"):
        OnlineLearner(pf, "ol_dpf", _adam(pf), options=LearningOptions(steps_per_window=0))
    with pytest.raises(ValueError, match="unknown optimiser"):
        make_optimizer(pf.parameters(), "sgd")
    # a negative max norm makes clip_grad_norm_ flip the gradients (ascent): refused
    for bad in (-1.0, 0.0):
        with pytest.raises(ValueError, match="grad_clip must be positive"):
            OnlineLearner(pf, "ol_dpf", _adam(pf), options=LearningOptions(grad_clip=bad))
        with pytest.raises(ValueError, match="grad_clip must be positive"):
            pretrain(pf, _short_stream(batch=4, steps=3), _adam(pf), batch_size=2, grad_clip=bad)
    # checkpoint_every=0 used to fail with ZeroDivisionError after the first window
    with pytest.raises(ValueError, match="checkpoint_every"):
        OnlineLearner(
            pf, "ol_dpf", _adam(pf), records=Recording(checkpoint_path="unused.pt", checkpoint_every=0)
        )
    # the option objects are checked by type and named: a plain dict is not silently read
    with pytest.raises(ValueError, match="options: expected a LearningOptions"):
        OnlineLearner(pf, "ol_dpf", _adam(pf), options={"steps_per_window": 2})
    with pytest.raises(ValueError, match="records: expected a Recording"):
        OnlineLearner(pf, "ol_dpf", _adam(pf), records=LearningOptions())
    with pytest.raises(ValueError, match="AfterEachStep: expected a callable"):
        AfterEachStep(3)


def test_the_learner_takes_the_filter_the_optimiser_the_loss_and_option_objects() -> None:
    parameters = list(inspect.signature(OnlineLearner).parameters)
    assert len(parameters) <= 8, parameters
    assert {"particle_filter", "optimizer", "loss_module", "options", "records", "plugins"} <= set(parameters)


def test_a_function_after_each_step_is_a_plugin_in_order() -> None:
    """``AfterEachStep`` runs after the plug-ins listed before it, once a step, with the window index."""
    pf, calls = _nf_filter(), []

    class First:
        def after_step(self, learner, window_index):
            calls.append(("first", window_index))

    after = AfterEachStep(lambda learner, index: calls.append(("function", index)))
    options = LearningOptions(steps_per_window=2)
    learner = OnlineLearner(
        pf, "ol_dpf", _adam(pf), window_length=5, options=options, plugins=[First(), after]
    )
    learner.run(_short_stream(steps=10))
    assert calls == [(name, k) for k in (0, 1) for _ in range(2) for name in ("first", "function")]


def test_two_steps_per_window() -> None:
    stream = _short_stream(steps=20)
    runs = {}
    for k in (1, 2):
        pf = _nf_filter()
        optimizer = _adam(pf, 0.01)
        torch.manual_seed(1)
        result = OnlineLearner(
            pf, "ol_dpf", optimizer, window_length=10, options=LearningOptions(steps_per_window=k)
        ).run(stream)
        steps = {int(s["step"]) for s in optimizer.state_dict()["state"].values()}
        runs[k] = (result, _state(pf), steps)
    (one, state_one, steps_one), (two, state_two, steps_two) = runs[1], runs[2]
    assert steps_one == {2} and steps_two == {4}  # K optimiser steps in each of the 2 windows
    assert len(two.metrics) == 2
    # the recorded estimates come from the window's first pass: identical in window 0
    assert torch.equal(one.errors[:, :10], two.errors[:, :10])
    assert not torch.equal(one.errors[:, 10:], two.errors[:, 10:])
    assert any(not torch.equal(state_one[k], state_two[k]) for k in state_one)


def test_grad_clip_caps_the_update_and_reports_the_pre_clip_norm() -> None:
    """With SGD the update is ``lr * grad``: its norm shows the clipped gradient."""
    stream = simulate_lgssm(_linear_params(), 2, 10, generator=torch.Generator().manual_seed(0))
    lr = 0.01

    def one_window(grad_clip):
        pf = _linear_filter(0, num_particles=32)
        before = _theta(pf)
        optimizer = torch.optim.SGD([p for p in pf.parameters() if p.requires_grad], lr=lr)
        torch.manual_seed(5)
        result = OnlineLearner(
            pf, "ol_dpf", optimizer, window_length=10, options=LearningOptions(grad_clip=grad_clip)
        ).run(stream)
        return result.metrics[0]["grad_norm"], (_theta(pf) - before).norm().item()

    norm, step = one_window(None)
    assert norm > 0
    assert step == pytest.approx(lr * norm, rel=1e-4)
    clipped_norm, clipped_step = one_window(norm / 4)
    assert clipped_norm == pytest.approx(norm, rel=1e-6)  # reported: the pre-clip norm
    assert clipped_step == pytest.approx(lr * norm / 4, rel=1e-4)  # applied: the capped gradient
    loose_norm, loose_step = one_window(10 * norm)
    assert loose_norm == pytest.approx(norm, rel=1e-6)
    assert loose_step == pytest.approx(step, rel=1e-6)


# --- the non-finite guard ---------------------------------------------------------------------


@pytest.mark.parametrize("method, quantity", [("ol_dpf", "loss"), ("pretrained", "state estimate")])
def test_non_finite_error_names_the_window(method: str, quantity: str) -> None:
    pf = _nf_filter()
    target = pf.step.module["likelihood"].measurement.mean_map.layer.weight
    snapshot = {}

    def poison(name: str, step: int) -> None:  # after window 1 is logged, break the model
        if step == 1 and not snapshot:
            snapshot.update(_state(pf))
            with torch.no_grad():
                target.fill_(float("nan"))

    optimizer = None if method == "pretrained" else _adam(pf, 0.01)
    learner = OnlineLearner(
        pf, method, optimizer, window_length=5, records=Recording(logger=_RecordingLogger(poison))
    )
    with pytest.raises(NonFiniteError, match=rf"non-finite {quantity} at window 2 \({method}\)"):
        learner.run(_short_stream())
    # the failing window's update was not applied: everything else is as after window 1
    for key, value in _state(pf).items():
        if "measurement.mean_map.layer.weight" not in key:
            assert torch.equal(value, snapshot[key]), key


def test_non_finite_error_is_a_floating_point_error() -> None:
    assert issubclass(NonFiniteError, FloatingPointError)


# --- checkpoints and resuming ------------------------------------------------------------------


def _comparable(metrics: list[dict[str, float]]) -> list[dict[str, float | str]]:
    return [{k: "nan" if math.isnan(v) else v for k, v in m.items() if k != "wall_time"} for m in metrics]


def _learner(
    method: str,
    path,
    every: int = 1,
    norm: bool = False,
    anchor_rate: float = 0.0,
    replay: bool = False,
    checked: bool = False,
) -> tuple[OnlineLearner, ParticleFilter]:
    pf = _nf_filter(seed=0)
    observation_norm = RunningObservationNorm(torch.zeros(D), torch.ones(D)) if norm else None
    plugins = [ParameterAnchor(anchor_rate)] if anchor_rate else []
    plugins += [EvidenceGate()] if checked else []
    if replay:
        draws = PretrainReplay(_short_stream(batch=4, seed=5), 0.5, batch_size=2, length=7)
        plugins.append(SupervisedReplay(draws))
    return OnlineLearner(
        pf,
        method,
        _adam(pf, 0.01),
        window_length=5,
        options=LearningOptions(observation_norm=observation_norm),
        records=Recording(checkpoint_path=path, checkpoint_every=every),
        plugins=plugins,
    ), pf


@pytest.mark.parametrize(
    "method, every, norm, replay, checked",
    [
        ("ol_dpf", 1, False, False, False),
        ("oracle", 1, False, False, False),
        ("ol_dpf", 2, False, False, False),
        ("ol_dpf", 2, True, False, False),
        ("ol_dpf", 2, False, True, False),
        ("replay", 1, False, True, False),
        ("ol_dpf", 2, False, False, True),
        ("oracle", 1, False, False, True),
    ],
)
def test_resume_equals_the_uninterrupted_run(
    tmp_path, method: str, every: int, norm: bool, replay: bool, checked: bool
) -> None:
    """``norm``: with the observation norm and an anchor; ``replay``: with replayed pre-training
    draws; ``checked``: behind the evidence gate (each carries state across windows)."""
    anchor = 0.2 if norm else 0.0
    stream = _short_stream(steps=30)  # 6 windows of 5 steps
    learner_a, pf_a = _learner(method, tmp_path / "a.pt", every, norm, anchor, replay, checked)
    torch.manual_seed(1)
    full = learner_a.run(stream)
    assert (tmp_path / "a.pt").exists()

    learner, _ = _learner(method, tmp_path / "b.pt", every, norm, anchor, replay, checked)
    torch.manual_seed(1)
    partial = learner.run(stream, stop_after=3)
    assert len(partial.metrics) == 3
    assert torch.isnan(partial.errors[:, 15:]).all()  # interrupted: windows 3-5 never ran
    assert torch.isnan(partial.evidence[:, 3:]).all() and not torch.isnan(partial.evidence[:, :3]).any()

    resumed_learner, pf_b = _learner(
        method, tmp_path / "b.pt", every, norm, anchor, replay, checked
    )  # a fresh filter, optimiser and replay generator
    torch.manual_seed(12345)  # the RNG state must come from the checkpoint
    resumed = resumed_learner.run(stream, resume=True)

    assert torch.equal(resumed.errors, full.errors)
    assert torch.equal(resumed.evidence, full.evidence)
    assert _comparable(resumed.metrics) == _comparable(full.metrics)
    state_a, state_b = pf_a.state_dict(), pf_b.state_dict()
    assert all(torch.equal(state_a[k], state_b[k]) for k in state_a)
    assert torch.equal(resumed.particles["x"], full.particles["x"])
    assert torch.equal(resumed.particles["log_weight"], full.particles["log_weight"])
    adam_a = learner_a.optimizer.state_dict()["state"]
    adam_b = resumed_learner.optimizer.state_dict()["state"]
    assert {int(s["step"]) for s in adam_b.values()} == {6}
    assert adam_a.keys() == adam_b.keys()
    for i in adam_a:
        assert torch.equal(adam_a[i]["exp_avg"], adam_b[i]["exp_avg"])
        assert torch.equal(adam_a[i]["exp_avg_sq"], adam_b[i]["exp_avg_sq"])
    # the checkpoint left at the end belongs to the finished run
    assert read_checkpoint(tmp_path / "b.pt")["windows_done"] == 6


def test_a_checkpoint_without_observation_norm_is_refused_by_a_learner_with_one(tmp_path) -> None:
    path = tmp_path / "ckpt.pt"
    learner, _ = _learner("ol_dpf", path)
    learner.run(_short_stream(steps=10), stop_after=1)
    normed, _ = _learner("ol_dpf", path, norm=True)
    with pytest.raises(ValueError, match="observation_norm: saved False, given True"):
        normed.run(_short_stream(steps=10), resume=True)


def test_observation_norm_feeds_the_filter_the_causally_mapped_stream() -> None:
    """A learner with the norm equals one without it on the stream mapped beforehand."""
    stream = _short_stream(steps=30)
    stream.set("observation", 20.0 * stream.get("observation") + 3.0)  # a gain and offset shift
    reference = RunningObservationNorm(torch.full((D,), 0.5), torch.full((D,), 2.0))
    mapped = []
    for window in RollingWindows(stream, 5):
        mapped.append(reference(window))
        reference.update(window)
    premapped = torch.cat([w.get("observation") for w in mapped], 1)
    runs = []
    for observations, norm in ((stream.get("observation"), True), (premapped, False)):
        learner, _ = _learner("ol_dpf", None, norm=norm)
        if norm:
            learner.observation_norm = RunningObservationNorm(torch.full((D,), 0.5), torch.full((D,), 2.0))
        torch.manual_seed(1)
        runs.append(
            learner.run(TensorDict({"observation": observations, "state": stream.get("state")}, [2, 30]))
        )
    torch.testing.assert_close(runs[0].errors, runs[1].errors)
    assert _comparable(runs[0].metrics) == _comparable(runs[1].metrics)


def test_anchor_rate_one_keeps_the_pre_trained_parameters_and_zero_changes_nothing() -> None:
    stream = _short_stream(steps=20)
    runs = {}
    for rate in (0.0, 0.5, 1.0):
        pf = _nf_filter(seed=0)
        before = _state(pf)
        torch.manual_seed(1)
        anchor = ParameterAnchor(rate)
        result = OnlineLearner(pf, "ol_dpf", _adam(pf, 0.01), window_length=5, plugins=[anchor]).run(stream)
        runs[rate] = (before, _state(pf), result)
    before, after, _ = runs[1.0]
    assert all(torch.equal(before[k], after[k]) for k in before)  # pulled all the way back each step
    plain_pf = _nf_filter(seed=0)
    torch.manual_seed(1)
    plain = OnlineLearner(plain_pf, "ol_dpf", _adam(plain_pf, 0.01), window_length=5).run(stream)
    assert torch.equal(plain.errors, runs[0.0][2].errors)
    # half way: every parameter ends nearer its start than the free run's (each step is halved)
    free, half = runs[0.0][1], runs[0.5][1]
    moved = [k for k in before if not torch.equal(before[k], free[k])]
    assert moved
    for k in moved:
        assert (half[k] - before[k]).norm() < (free[k] - before[k]).norm(), k
    with pytest.raises(ValueError, match=r"anchor_rate must be in \[0, 1\]"):
        ParameterAnchor(1.5)


def test_resume_with_another_anchor_rate_is_refused(tmp_path) -> None:
    path = tmp_path / "ckpt.pt"
    learner, _ = _learner("ol_dpf", path)
    learner.run(_short_stream(steps=10), stop_after=1)
    pf = _nf_filter(seed=0)
    anchored = OnlineLearner(
        pf,
        "ol_dpf",
        _adam(pf, 0.01),
        window_length=5,
        records=Recording(checkpoint_path=path),
        plugins=[ParameterAnchor(0.1)],
    )
    with pytest.raises(ValueError, match=r"anchor_rate: saved <absent>, given 0\.1"):
        anchored.run(_short_stream(steps=10), resume=True)


class _CountingPlugin:
    """A plug-in with every part of the protocol: counts its steps (state), adds a zero loss,
    reports the count per window and puts its name in the set-up."""

    def __init__(self, name: str = "counter") -> None:
        self.name, self.count, self.attached_to = name, torch.zeros(()), None

    def attach(self, learner: OnlineLearner) -> None:
        self.attached_to = learner

    def extra_loss(self, learner: OnlineLearner, where: str) -> torch.Tensor:
        return 0.0 * sum(p.sum() for p in learner.parameters)

    def after_step(self, learner: OnlineLearner, window_index: int) -> None:
        self.count += 1

    def metrics(self, learner: OnlineLearner, window_index: int) -> dict[str, float]:
        return {"count": self.count.item()}

    def setup(self) -> dict[str, str]:
        return {self.name: "on"}

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {"count": self.count.clone()}

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        self.count = state["count"].clone()


def test_a_plugins_parts_run_and_its_state_and_set_up_go_with_the_checkpoints(tmp_path) -> None:
    """Each part of the protocol is called; a resume restores the plug-in's state (the count
    goes on as in the uninterrupted run); a resume without it, or with another set-up value,
    is refused naming its entry."""
    stream, path = _short_stream(steps=30), tmp_path / "ckpt.pt"

    def learner(plugins, path=path):
        pf = _nf_filter(seed=0)
        return OnlineLearner(
            pf,
            "ol_dpf",
            _adam(pf, 0.01),
            window_length=5,
            options=LearningOptions(steps_per_window=2),
            records=Recording(checkpoint_path=path, checkpoint_every=1),
            plugins=plugins,
        )

    plugin = _CountingPlugin()
    full = learner([plugin], tmp_path / "full.pt")
    assert plugin.attached_to is full
    torch.manual_seed(1)
    counts = [m["count"] for m in full.run(stream).metrics]
    assert counts == [2.0, 4.0, 6.0, 8.0, 10.0, 12.0]  # two steps a window
    torch.manual_seed(1)
    learner([_CountingPlugin()]).run(stream, stop_after=2)
    with pytest.raises(ValueError, match=r"counter: saved 'on', given <absent>"):
        learner([]).run(stream, resume=True)
    with pytest.raises(ValueError, match=r"other: saved <absent>, given 'on'"):
        learner([_CountingPlugin("other")]).run(stream, resume=True)
    resumed = learner([_CountingPlugin()]).run(stream, resume=True)
    assert [m["count"] for m in resumed.metrics] == counts


def test_a_plugin_may_not_reuse_a_set_up_name() -> None:
    pf = _nf_filter()
    own = OnlineLearner(pf, "ol_dpf", _adam(pf), plugins=[_CountingPlugin("window_length")])
    with pytest.raises(ValueError, match="its set-up entry 'window_length' is already in"):
        own.setup(_short_stream())
    twice = OnlineLearner(pf, "ol_dpf", _adam(pf), plugins=[_CountingPlugin(), _CountingPlugin()])
    with pytest.raises(ValueError, match="its set-up entry 'counter' is already in"):
        twice.run(_short_stream())
    with pytest.raises(ValueError, match="'pretrained' never learns: it takes no plug-in's extra loss"):
        OnlineLearner(pf, "pretrained", plugins=[_CountingPlugin()])


def test_resume_without_a_checkpoint_starts_afresh(tmp_path) -> None:
    stream = _short_stream(steps=10)
    learner, _ = _learner("ol_dpf", None)
    torch.manual_seed(1)
    plain = learner.run(stream)
    learner, _ = _learner("ol_dpf", tmp_path / "none_yet.pt")
    torch.manual_seed(1)
    resumed = learner.run(stream, resume=True)
    assert torch.equal(plain.errors, resumed.errors)
    assert (tmp_path / "none_yet.pt").exists()


def test_corrupted_checkpoint_raises_runtime_error(tmp_path) -> None:
    path = tmp_path / "ckpt.pt"
    path.write_bytes(b"this is not a checkpoint")
    learner, _ = _learner("ol_dpf", path)
    with pytest.raises(RuntimeError, match="unreadable"):
        learner.run(_short_stream(steps=10), resume=True)


def test_truncated_checkpoint_raises_runtime_error(tmp_path) -> None:
    path = tmp_path / "ckpt.pt"
    learner, _ = _learner("ol_dpf", path)
    learner.run(_short_stream(steps=10))
    path.write_bytes(path.read_bytes()[:200])
    learner, _ = _learner("ol_dpf", path)
    with pytest.raises(RuntimeError, match=r"ckpt\.pt is unreadable"):
        learner.run(_short_stream(steps=10), resume=True)


def test_checkpoint_of_another_method_raises_value_error(tmp_path) -> None:
    path = tmp_path / "ckpt.pt"
    learner, _ = _learner("ol_dpf", path)
    learner.run(_short_stream(steps=10), stop_after=1)
    oracle, _ = _learner("oracle", path)
    with pytest.raises(ValueError, match="method: saved 'ol_dpf', given 'oracle'"):
        oracle.run(_short_stream(steps=10), resume=True)


# --- pre-training ------------------------------------------------------------------------------


def test_pretrain_reduces_the_supervised_loss() -> None:
    """Learnable (A, C) started at C = 0.5 I on data with C = 2 I: 30 steps of batch 10."""
    pf = _linear_filter(0, num_particles=32)
    data = simulate_lgssm(_linear_params(), 100, 10, generator=torch.Generator().manual_seed(0))
    seen = []
    losses = pretrain(
        pf,
        data,
        _adam(pf, 0.05),
        epochs=3,
        batch_size=10,
        generator=torch.Generator().manual_seed(0),
        callback=lambda step, value: seen.append((step, value)),
        member_losses=(member_losses := []),
    )
    assert len(losses) == 30
    assert seen == list(enumerate(losses, start=1))
    assert member_losses == [[value] for value in losses], "one filter: its loss is the member's"
    assert all(math.isfinite(v) for v in losses)
    first, last = sum(losses[:10]) / 10, sum(losses[-10:]) / 10
    assert last < first, (first, last)
    C = pf.step.module["likelihood"].measurement.mean_map.layer.weight.detach()
    assert (C.diagonal() > 0.5).all()  # moved toward 2 I


def test_pretrain_argument_checks() -> None:
    pf = _nf_filter(ensemble_size=2)
    data = _short_stream(batch=5, steps=4)
    with pytest.raises(ValueError, match="cannot be split among 2"):
        pretrain(pf, data, _adam(pf), ensemble_size=2, batch_size=1)
    with pytest.raises(ValueError, match="batch_size"):
        pretrain(pf, _short_stream(batch=4, steps=4), _adam(pf), ensemble_size=2, batch_size=3)


def _ensemble_pretrain(pf, trajectories, optimizer, members: int, **options):
    """Seeded ensemble pre-training; the summed losses and the ``(steps, members)`` member losses."""
    torch.manual_seed(2)
    member_losses: list[list[float]] = []
    losses = pretrain(
        pf,
        trajectories,
        optimizer,
        ensemble_size=members,
        generator=torch.Generator().manual_seed(0),
        member_losses=member_losses,
        **options,
    )
    return losses, torch.tensor(member_losses)


@pytest.mark.parametrize("grad_clip", [None, 0.5])
def test_ensemble_pretraining_keeps_members_independent(grad_clip) -> None:
    """Perturbing member 1's trajectories must not change member 0's parameters, with gradient
    clipping too (per member)."""
    members, per_member = 2, 6
    data = simulate_lgssm(
        lgssm_params(D, "pretrain", "paper"),
        members * per_member,
        5,
        generator=torch.Generator().manual_seed(0),
    )
    perturbed = data.clone()
    perturbed["observation"][per_member:] += 1.0
    perturbed["state"][per_member:] *= -1.0

    def train(trajectories):
        pf = _nf_filter(seed=0, ensemble_size=members, num_particles=8)
        optimizer = make_optimizer(pf.parameters(), "adamw", lr=0.01)
        options = {"epochs": 1, "batch_size": 3, "grad_clip": grad_clip}
        losses, member_losses = _ensemble_pretrain(pf, trajectories, optimizer, members, **options)
        return dict(pf.named_parameters()), losses, member_losses

    reference, losses, member_losses = train(data)
    changed, _, changed_member_losses = train(perturbed)
    assert len(losses) == 2
    assert member_losses.shape == (2, members)
    assert member_losses.sum(1).tolist() == pytest.approx(losses, rel=1e-6)
    assert torch.equal(member_losses[:, 0], changed_member_losses[:, 0]), "member 0's loss moved"
    assert not torch.equal(member_losses[:, 1], changed_member_losses[:, 1])
    assert all(p.shape[0] == members for p in reference.values()), "every parameter has a member axis"
    initial = dict(_nf_filter(seed=0, ensemble_size=members, num_particles=8).named_parameters())
    moved_0 = [n for n, p in reference.items() if not torch.equal(p[0], initial[n][0])]
    assert moved_0, "member 0 did not train"
    leaked = [n for n, p in reference.items() if not torch.equal(p[0], changed[n][0])]
    assert not leaked, f"member 1's data changed member 0's parameters: {leaked}"
    differs_1 = [n for n, p in reference.items() if not torch.equal(p[1], changed[n][1])]
    assert differs_1, "member 1 should depend on its own data"


def test_online_clipping_keeps_members_independent() -> None:
    """The oracle with a small ``grad_clip`` on two members: perturbing member 1's stream leaves
    member 0's parameters exactly as they were (each member is clipped by its own norm)."""
    stream = _short_stream(batch=2, steps=30)
    perturbed = stream.clone()
    perturbed["observation"][1] += 1.0

    def learn(data):
        pf = _nf_filter(seed=0, ensemble_size=2, num_particles=8)
        optimizer = make_optimizer(pf.parameters(), "adam", lr=0.01)
        torch.manual_seed(4)
        learner = OnlineLearner(
            pf,
            "oracle",
            optimizer,
            window_length=10,
            options=LearningOptions(grad_clip=0.01, ensemble_size=2),
        )
        result = learner.run(data)
        return dict(pf.named_parameters()), result

    reference, result = learn(stream)
    changed, _ = learn(perturbed)
    assert all(m["grad_norm"] > 0.01 for m in result.metrics), "not vacuous: every window is clipped"
    assert all(torch.equal(p[0], changed[n][0]) for n, p in reference.items())
    assert not all(torch.equal(p[1], changed[n][1]) for n, p in reference.items())


def _pretrain_with_snapshots(keep_best: bool, members: int = 2):
    """Adam pre-training of an ensemble; the parameters and Adam moments before every step and after
    the last (``snapshots[k]`` is what step ``k`` evaluated), and each step's member losses."""
    pf = _nf_filter(seed=0, ensemble_size=members, num_particles=8)
    optimizer = make_optimizer(pf.parameters(), "adam", lr=0.05)  # large: the losses go up and down
    parameters = list(pf.parameters())
    snapshots = []

    def snapshot(*_) -> None:
        moments = ("exp_avg", "exp_avg_sq")
        states = [optimizer.state.get(p, {}) for p in parameters]
        snapshots.append(
            [
                {"parameter": p.detach().clone(), **{k: state[k].clone() for k in moments if k in state}}
                for p, state in zip(parameters, states, strict=True)
            ]
        )

    snapshot()
    stream = _short_stream(batch=members * 4, steps=5)
    options = {"epochs": 3, "batch_size": 1, "callback": snapshot, "keep_best": keep_best}
    _, member_losses = _ensemble_pretrain(pf, stream, optimizer, members, **options)
    return parameters, optimizer, snapshots, member_losses


def test_keep_best_ends_each_member_at_its_lowest_loss() -> None:
    """Each member's parameters and bias-corrected Adam moments are those its lowest-loss step
    evaluated, as recorded by a run without ``keep_best`` (the same draws: keeping the best
    consumes no randomness)."""
    _, _, snapshots, reference_losses = _pretrain_with_snapshots(keep_best=False)
    parameters, optimizer, _, losses = _pretrain_with_snapshots(keep_best=True)
    assert torch.equal(losses, reference_losses)
    best_steps = losses.argmin(0)
    steps = losses.shape[0]
    interior = (best_steps > 0) & (best_steps < steps - 1)  # not vacuous: neither the start nor the end
    assert interior.any() and best_steps[0] != best_steps[1], best_steps
    beta = dict(zip(("exp_avg", "exp_avg_sq"), optimizer.param_groups[0]["betas"], strict=True))
    for member, step in enumerate(best_steps.tolist()):
        for p, kept in zip(parameters, snapshots[step], strict=True):
            assert torch.equal(p[member], kept["parameter"][member])
            for name, b in beta.items():
                # Adam had taken `step` steps there and `steps` at the end: the bias-corrected
                # moment m / (1 - b^t) must be the best step's.
                restored = optimizer.state[p][name][member] / (1 - b**steps)
                expected = kept[name][member] / (1 - b**step) if step else torch.zeros_like(p[member])
                torch.testing.assert_close(restored, expected, rtol=1e-6, atol=0.0)


def test_one_filters_best_parameters_are_those_of_its_lowest_loss_step() -> None:
    """One filter keeps its tensors by copying them in place (no member mask): after later steps
    move them, restore gives the parameter and the bias-corrected Adam moments of the step with
    the lowest loss, as snapshotted then, and the same as the one-member ensemble's masked path."""
    losses = [5.0, 3.0, 4.0, 2.0, 6.0, 2.5]  # lowest at record 3, after an earlier improvement
    kept: dict[str, dict[str, torch.Tensor]] = {}
    for name, members in (("one filter", None), ("one-member ensemble", 1)):
        weight = torch.nn.Parameter(torch.tensor([[1.0, -2.0, 0.5]]))
        optimizer = torch.optim.Adam([weight], lr=0.1)
        best = BestMembers([weight], optimizer, members)
        generator = torch.Generator().manual_seed(0)
        snapshot = {}
        for step, loss in enumerate(losses):
            best.record(torch.tensor([loss]))
            if step == 3:
                state = optimizer.state[weight]
                snapshot = {"parameter": weight.detach().clone(), "exp_avg": state["exp_avg"].clone()}
            weight.grad = torch.randn(weight.shape, generator=generator)
            optimizer.step()
        best.restore()
        assert best.best_steps.tolist() == [3]
        assert torch.equal(weight.detach(), snapshot["parameter"])
        corrected = optimizer.state[weight]["exp_avg"] / (1 - 0.9 ** len(losses))
        torch.testing.assert_close(corrected, snapshot["exp_avg"] / (1 - 0.9**3), rtol=1e-6, atol=0.0)
        kept[name] = {"parameter": weight.detach().clone(), **optimizer.state[weight]}
    for key, value in kept["one filter"].items():
        assert torch.equal(value, kept["one-member ensemble"][key]), key


def test_keep_best_needs_the_member_axis_and_one_loss_per_member() -> None:
    weight = torch.nn.Parameter(torch.zeros(3, 2))
    optimizer = torch.optim.SGD([weight], lr=0.1)
    with pytest.raises(ValueError, match="member axis first \\(2 members\\), got shape \\(3, 2\\)"):
        BestMembers([weight], optimizer, ensemble_size=2)
    best = BestMembers([weight], optimizer, ensemble_size=3)
    with pytest.raises(ValueError, match="expected shape \\(3,\\), got \\(2,\\)"):
        best.record(torch.zeros(2))


def _row_pattern(shape, dtype=None, device=None, low=0.0, high=1.0) -> torch.Tensor:
    """A fixed pattern over every axis but the first (the batch), the same for every row."""
    shape = tuple(shape)
    tail = shape[1:]
    count = 1
    for size in tail:
        count *= size
    values = (torch.arange(count, dtype=torch.float64) * 0.618034) % 1.0
    values = low + (high - low) * values
    return values.reshape(tail).expand(shape).to(dtype=dtype or torch.float32, device=device).contiguous()


def test_chunked_pretraining_takes_the_same_step(monkeypatch) -> None:
    """With the random draws replaced by a pattern that is the same for every row, accumulating
    the gradient over chunks gives the same pre-training step as one pass over the batch."""
    import copy

    from oldpf_td.data.lgssm import lgssm_params, simulate_lgssm
    from oldpf_td.modules.nfdpf import nf_dpf
    from oldpf_td.modules.priors import UniformBoxPrior
    from oldpf_td.offline import pretrain

    def patterned_rand(*size, dtype=None, device=None, **_):
        shape = size[0] if len(size) == 1 and isinstance(size[0], tuple | list | torch.Size) else size
        return _row_pattern(shape, dtype, device, 0.05, 0.95)

    def patterned_randn_like(x, **_):
        return _row_pattern(x.shape, x.dtype, x.device, -1.5, 1.5)

    monkeypatch.setattr(torch, "rand", patterned_rand)
    monkeypatch.setattr(torch, "randn_like", patterned_randn_like)
    data = simulate_lgssm(
        lgssm_params(2, "pretrain", "code"), 8, 5, generator=torch.Generator().manual_seed(0)
    )
    prior = UniformBoxPrior.from_states(data["state"])
    whole = nf_dpf(2, 2, prior, num_particles=6)
    start = copy.deepcopy(whole)
    chunked = copy.deepcopy(whole)
    for model, chunk in ((whole, None), (chunked, 2)):
        optimizer = torch.optim.SGD(model.parameters(), lr=1e-4)
        pretrain(
            model, data, optimizer, batch_size=4, generator=torch.Generator().manual_seed(1), chunk_size=chunk
        )
    for (name, a), b in zip(whole.named_parameters(), chunked.parameters()):
        assert torch.allclose(a, b, atol=1e-6, rtol=1e-5), name
    assert any(not torch.equal(a, b) for a, b in zip(whole.parameters(), start.parameters()))


def _sgd_step_change(pf: ParticleFilter, learn) -> dict[str, torch.Tensor]:
    """Each parameter's change in one plain SGD step (lr 1) on the loss ``learn()`` builds."""
    before = {n: p.detach().clone() for n, p in pf.named_parameters()}
    learn()
    return {n: p.detach() - before[n] for n, p in pf.named_parameters()}


@pytest.mark.parametrize("method", ["ol_dpf", "replay"])
def test_replay_adds_the_weighted_supervised_gradient_of_its_draw(method: str) -> None:
    """One learner step equals minus (the window's ELBO gradient, for ``ol_dpf``) plus the
    weight times the supervised gradient on the same replay draw, built by hand from the same
    random streams."""
    window, pretraining = _short_stream(steps=5), _short_stream(batch=4, steps=8, seed=5)
    weight = 0.3

    def replay() -> PretrainReplay:
        return PretrainReplay(
            pretraining, weight, batch_size=2, length=6, generator=torch.Generator().manual_seed(9)
        )

    pf = _nf_filter(seed=0)
    sgd = torch.optim.SGD(pf.parameters(), lr=1.0)
    learner = OnlineLearner(pf, method, sgd, window_length=5, plugins=[SupervisedReplay(replay())])
    torch.manual_seed(1)
    by_learner = _sgd_step_change(pf, lambda: learner.run(window))

    pf = _nf_filter(seed=0)
    draws = replay()

    def by_hand() -> None:
        torch.manual_seed(1)
        with torch.set_grad_enabled(method == "ol_dpf"):
            elbo = OnlineELBOLoss(pf)(window)["loss_elbo"]
        supervised = SupervisedLoss(pf)(draws.sample())["loss_supervised"]
        loss = (elbo if method == "ol_dpf" else 0.0) + weight * supervised
        grads = torch.autograd.grad(loss, list(pf.parameters()), allow_unused=True)
        with torch.no_grad():
            for p, g in zip(pf.parameters(), grads, strict=True):
                if g is not None:
                    p -= g

    expected = _sgd_step_change(pf, by_hand)
    assert any(change.abs().max() > 1e-4 for change in expected.values())
    for name, change in expected.items():
        torch.testing.assert_close(by_learner[name], change, rtol=1e-4, atol=1e-6, msg=name)


def test_replay_draws_each_member_from_its_own_trajectories() -> None:
    """Two members learning only from replay: changing member 1's pre-training set leaves
    member 0's parameters bit for bit, and member 1's not."""
    pretraining = _short_stream(batch=6, steps=8, seed=5)  # member 0: rows 0-2, member 1: rows 3-5
    perturbed = pretraining.clone()
    perturbed["state"][3:] += 1.0

    def learn(data):
        pf = _nf_filter(seed=0, ensemble_size=2, num_particles=8)
        draws = SupervisedReplay(PretrainReplay(data, 1.0, ensemble_size=2, batch_size=2))
        torch.manual_seed(4)
        learner = OnlineLearner(
            pf,
            "replay",
            _adam(pf, 0.01),
            window_length=5,
            options=LearningOptions(ensemble_size=2),
            plugins=[draws],
        )
        result = learner.run(_short_stream(batch=2, steps=15))
        assert all(math.isfinite(m["replay_loss"]) for m in result.metrics)
        return dict(pf.named_parameters())

    reference, changed = learn(pretraining), learn(perturbed)
    assert all(torch.equal(p[0], changed[n][0]) for n, p in reference.items())
    assert not all(torch.equal(p[1], changed[n][1]) for n, p in reference.items())


def test_replay_draws_slices_of_the_members_rows() -> None:
    rows = torch.arange(6.0).reshape(6, 1, 1) * 100 + torch.arange(8.0).reshape(1, 8, 1)  # row * 100 + step
    data = TensorDict({"observation": torch.zeros(6, 8, 1), "state": rows}, [6, 8])
    replay = PretrainReplay(data, 1.0, ensemble_size=2, batch_size=3, length=3)
    starts = set()
    for _ in range(40):
        state = replay.sample()["state"][..., 0]
        row, step = state // 100, state % 100
        assert sorted(row[:3, 0].tolist()) == [0, 1, 2] and sorted(row[3:, 0].tolist()) == [3, 4, 5]
        assert torch.equal(step, step[:, :1] + torch.arange(3))  # consecutive steps of one row
        assert (row == row[:, :1]).all()
        starts.add(int(step[0, 0]))
    assert starts == set(range(6))  # every start 0..5 is drawn (40 draws: missing one has p < 6 * (5/6)^40)


def test_replay_argument_checks(tmp_path) -> None:
    data = _short_stream(batch=4, steps=8)
    with pytest.raises(KeyError, match="'state'"):
        PretrainReplay(data.exclude("state"), 1.0)
    with pytest.raises(ValueError, match=r"replay\.weight\) must be positive"):
        PretrainReplay(data, 0.0)
    with pytest.raises(ValueError, match="cannot be split among 3"):
        PretrainReplay(data, 1.0, ensemble_size=3)
    with pytest.raises(ValueError, match="at most 2 \\(trajectories per member\\)"):
        PretrainReplay(data, 1.0, ensemble_size=2, batch_size=3)
    with pytest.raises(ValueError, match="at most the trajectories' 8 steps"):
        PretrainReplay(data, 1.0, length=9)
    pf = _nf_filter()
    with pytest.raises(ValueError, match="method 'replay' needs replay trajectories"):
        OnlineLearner(pf, "replay", _adam(pf))
    with pytest.raises(ValueError, match="'pretrained' never learns"):
        OnlineLearner(pf, "pretrained", plugins=[SupervisedReplay(PretrainReplay(data, 1.0))])
    learner, _ = _learner("ol_dpf", tmp_path / "ckpt.pt")
    learner.run(_short_stream(steps=10), stop_after=1)
    with_replay, _ = _learner("ol_dpf", tmp_path / "ckpt.pt", replay=True)
    with pytest.raises(ValueError, match=r"replay: saved <absent>, given \{'weight': 0.5, "):
        with_replay.run(_short_stream(steps=10), resume=True)
