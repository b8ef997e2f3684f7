"""Many passes over a recorded series (OnlineLearner.run(passes=K), issue 36 item 4).

- Each pass restarts the particle cloud from the prior: with a learning rate of 0, the passes
  of one run are the single-pass runs of fresh learners whose generators hold the states the
  passes start from.
- Everything else carries on: ``passes=K`` equals ``K`` calls of ``run`` in a row, to the bit,
  with the optimiser's moments (Adam's step count grows over the passes) and the scheduler's.
- The scheduler steps once per optimiser step or once per pass, and its state is in the
  checkpoints: a resumed run equals the uninterrupted one.
"""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from oldpf_td.data.lgssm import lgssm_params, simulate_lgssm
from oldpf_td.modules.filter import ParticleFilter
from oldpf_td.modules.nfdpf import nf_dpf
from oldpf_td.modules.priors import GaussianPrior
from oldpf_td.online import LearningOptions, OnlineLearner, Recording

D, WINDOW, STEPS = 2, 10, 40
WINDOWS = STEPS // WINDOW


def _filter(seed: int = 0) -> ParticleFilter:
    torch.manual_seed(seed)
    return nf_dpf(D, D, GaussianPrior(torch.zeros(D), torch.eye(D)), num_particles=16, hidden=(8,))


def _stream() -> TensorDict:
    params = lgssm_params(D, "pretrain", "paper")
    return simulate_lgssm(params, 2, STEPS, generator=torch.Generator().manual_seed(3))


def _learner(
    lr: float = 0.01, scheduler=None, interval: str = "step", steps_per_window: int = 1, **records
) -> OnlineLearner:
    pf = _filter()
    optimizer = torch.optim.Adam(pf.parameters(), lr=lr) if lr else torch.optim.SGD(pf.parameters(), lr=0.0)
    lr_scheduler = None if scheduler is None else scheduler(optimizer)
    options = LearningOptions(
        steps_per_window=steps_per_window, lr_scheduler=lr_scheduler, scheduler_interval=interval
    )
    return OnlineLearner(
        pf, "ol_dpf", optimizer, window_length=WINDOW, options=options, records=Recording(**records)
    )


def _seeded(seed: int = 5) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _parameters(learner: OnlineLearner) -> list[torch.Tensor]:
    return [p.detach().clone() for p in learner.particle_filter.parameters()]


def test_with_no_learning_each_pass_is_an_independent_single_pass_run() -> None:
    stream = _stream()
    learner = _learner(lr=0.0)
    before = _parameters(learner)
    run = learner.run(stream, passes=2, generator=_seeded())
    assert all(torch.equal(a, b) for a, b in zip(before, _parameters(learner), strict=True))

    generator = _seeded()
    first = _learner(lr=0.0).run(stream, generator=generator)
    second_start = torch.Generator()
    second_start.set_state(generator.get_state())  # where the first pass left the stream
    second = _learner(lr=0.0).run(stream, generator=second_start)
    for index, single in enumerate((first, second)):
        assert torch.equal(run.pass_errors[index], single.errors)
        assert torch.equal(run.pass_evidence[index], single.evidence)
    assert not torch.equal(run.pass_errors[0], run.pass_errors[1])  # other draws, the same start
    assert torch.equal(run.errors, second.errors) and torch.equal(run.evidence, second.evidence)
    assert torch.equal(run.particles["x"], second.particles["x"])


def test_passes_are_consecutive_runs_keeping_the_optimiser_and_scheduler() -> None:
    stream = _stream()

    def halving(optimizer):
        return torch.optim.lr_scheduler.StepLR(optimizer, step_size=1, gamma=0.5)

    learner = _learner(scheduler=halving, interval="pass", steps_per_window=2)
    run = learner.run(stream, passes=3, generator=_seeded())
    twin, generator = _learner(scheduler=halving, interval="pass", steps_per_window=2), _seeded()
    singles = [twin.run(stream, generator=generator) for _ in range(3)]

    assert all(torch.equal(a, b) for a, b in zip(_parameters(learner), _parameters(twin), strict=True))
    assert torch.equal(run.pass_errors, torch.stack([s.errors for s in singles]))
    assert [m["pass"] for m in run.metrics] == [p for p in range(3) for _ in range(WINDOWS)]
    assert [m["loss"] for m in run.metrics] == [m["loss"] for s in singles for m in s.metrics]
    assert learner.optimizer.param_groups[0]["lr"] == 0.01 * 0.5**3
    adam = learner.optimizer.state[learner.parameters[0]]
    assert int(adam["step"]) == 3 * WINDOWS * 2  # the moments carried over the passes


def test_a_per_step_scheduler_steps_after_every_optimiser_step() -> None:
    def decay(optimizer):
        return torch.optim.lr_scheduler.ExponentialLR(optimizer, gamma=0.9)

    learner = _learner(scheduler=decay, steps_per_window=2)
    run = learner.run(_stream(), passes=2, generator=_seeded())
    torch.testing.assert_close(learner.optimizer.param_groups[0]["lr"], 0.01 * 0.9 ** (2 * WINDOWS * 2))
    assert run.pass_errors.shape == (2, 2, STEPS) and run.pass_evidence.shape == (2, 2, WINDOWS)


def test_one_pass_keeps_the_result_as_it_was() -> None:
    run = _learner().run(_stream(), generator=_seeded())
    assert "pass" not in run.metrics[0] and len(run.metrics) == WINDOWS
    assert torch.equal(run.pass_errors, run.errors.unsqueeze(0))


def test_the_scheduler_state_is_in_the_checkpoint(tmp_path) -> None:
    stream, path = _stream(), tmp_path / "run.pt"

    def decay(optimizer):  # a closed form of the step count, which the optimiser's state lacks
        return torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: 1 / (1 + step))

    whole = _learner(scheduler=decay)
    whole.run(stream, generator=_seeded())
    _learner(scheduler=decay, checkpoint_path=path, checkpoint_every=1).run(
        stream, stop_after=2, generator=_seeded()
    )
    resumed = _learner(scheduler=decay, checkpoint_path=path, checkpoint_every=1)
    resumed.run(stream, resume=True, generator=torch.Generator())
    assert (
        resumed.optimizer.param_groups[0]["lr"]
        == whole.optimizer.param_groups[0]["lr"]
        == 0.01 / (1 + WINDOWS)
    )
    assert all(torch.equal(a, b) for a, b in zip(_parameters(whole), _parameters(resumed), strict=True))


def test_what_several_passes_cannot_do_is_refused(tmp_path) -> None:
    stream = _stream()
    with pytest.raises(ValueError, match="passes must be"):
        _learner().run(stream, passes=0)
    with pytest.raises(ValueError, match="drop checkpoint_path, stop_after"):
        _learner(checkpoint_path=tmp_path / "run.pt").run(stream, passes=2, stop_after=1)
    with pytest.raises(ValueError, match="'step', 'pass'"):
        _learner(interval="window")
    other = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=0.1)
    with pytest.raises(ValueError, match="the learner's optimizer"):
        _learner(scheduler=lambda _: torch.optim.lr_scheduler.StepLR(other, 1))
    with pytest.raises(ValueError, match="ReduceLROnPlateau"):
        _learner(scheduler=torch.optim.lr_scheduler.ReduceLROnPlateau)
