"""A learner's record of chosen parameters over the windows, the scheduler's step count, and
several copies of one series as a stream (issue 37, the friction a user met).

- ``record_parameters``: one entry a window, equal to the values a hook sees after the window's
  optimiser steps; names or a callable; over passes; kept by the checkpoints, so a resumed run's
  record is the uninterrupted run's; unknown names refused, naming the known ones.
- ``scheduler_steps``: the number of times the learner steps its scheduler, counted by one.
- ``as_stream(copies=C)``: the series repeated as rows, as ``np.tile`` lays them out.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from oldpf_td import (
    AfterEachStep,
    LearningOptions,
    OnlineLearner,
    OnlineResult,
    Recording,
    as_stream,
    scheduler_steps,
)
from oldpf_td.data.lgssm import lgssm_params, simulate_lgssm
from oldpf_td.modules.filter import ParticleFilter
from oldpf_td.modules.nfdpf import nf_dpf
from oldpf_td.modules.priors import GaussianPrior
from oldpf_td.optim import decreasing_step, make_optimizer

D, WINDOW, STEPS = 2, 10, 35  # four windows, the last of five steps


def _filter() -> ParticleFilter:
    torch.manual_seed(0)
    return nf_dpf(D, D, GaussianPrior(torch.zeros(D), torch.eye(D)), num_particles=8, hidden=(4,))


def _stream() -> TensorDict:
    stream = simulate_lgssm(
        lgssm_params(D, "pretrain", "paper"), 2, STEPS, generator=torch.Generator().manual_seed(3)
    )
    return stream.exclude("state")


def _chosen(pf: ParticleFilter, count: int = 2) -> list[str]:
    return [name for name, _ in pf.named_parameters()][:count]


def _run(
    record, passes: int = 1, **options
) -> tuple[OnlineResult, list[dict[str, torch.Tensor]], ParticleFilter]:
    """A run recording ``record``, and what a hook saw after each optimiser step."""
    pf = _filter()
    names = _chosen(pf)
    seen: list[dict[str, torch.Tensor]] = []

    def hook(learner: OnlineLearner, window: int) -> None:
        values = dict(pf.named_parameters())
        seen.append({name: values[name].detach().clone() for name in names})

    records = Recording(record_parameters=record(pf) if callable(record) else record, **options)
    optimizer = torch.optim.Adam(pf.parameters(), lr=0.05)
    learner = OnlineLearner(
        pf, "ol_dpf", optimizer, window_length=WINDOW, records=records, plugins=[AfterEachStep(hook)]
    )
    result = learner.run(_stream(), generator=torch.Generator().manual_seed(1), passes=passes)
    return result, seen, pf


def test_recorded_parameters_are_the_values_after_each_windows_steps() -> None:
    pf = _filter()
    names = _chosen(pf)
    result, seen, trained = _run(names)
    assert len(result.parameters) == len(result.metrics) == 4 == len(seen)
    for recorded, hooked in zip(result.parameters, seen):
        assert list(recorded) == names
        assert all(torch.equal(recorded[name], hooked[name]) for name in names)
    history = result.parameter_history(names[0])
    assert history.shape == (4, *dict(trained.named_parameters())[names[0]].shape)
    assert torch.equal(history[-1], dict(trained.named_parameters())[names[0]].detach())
    assert not torch.equal(history[0], history[-1])  # it learned: the record moves
    with pytest.raises(KeyError, match="'nothing' was not recorded; recorded: "):
        result.parameter_history("nothing")


def test_a_callable_records_a_transform_over_several_passes() -> None:
    def record(pf: ParticleFilter):
        name = _chosen(pf, 1)[0]
        return lambda learner: {"doubled": 2 * dict(pf.named_parameters())[name]}

    result, seen, pf = _run(record, passes=2)
    name = _chosen(pf, 1)[0]
    assert len(result.parameters) == 8 == len(seen)
    for recorded, hooked in zip(result.parameters, seen):
        assert torch.equal(recorded["doubled"], 2 * hooked[name]) and not recorded["doubled"].requires_grad


def test_a_resumed_run_records_what_the_uninterrupted_run_records(tmp_path) -> None:
    pf = _filter()
    names = _chosen(pf)
    whole, _, _ = _run(names)
    path = tmp_path / "run.ckpt"
    first = _learner_with_checkpoint(names, path)
    first.run(_stream(), generator=torch.Generator().manual_seed(1), stop_after=2)
    resumed = _learner_with_checkpoint(names, path).run(
        _stream(), generator=torch.Generator().manual_seed(1), resume=True
    )
    assert len(resumed.parameters) == 4
    for a, b in zip(resumed.parameters, whole.parameters):
        assert all(torch.equal(a[name], b[name]) for name in names)


def _learner_with_checkpoint(names: list[str], path) -> OnlineLearner:
    pf = _filter()
    return OnlineLearner(
        pf,
        "ol_dpf",
        torch.optim.Adam(pf.parameters(), lr=0.05),
        window_length=WINDOW,
        records=Recording(record_parameters=names, checkpoint_path=path, checkpoint_every=1),
    )


@pytest.mark.parametrize(
    ("record", "match"),
    [
        (["no.such.parameter"], r"unknown names \['no.such.parameter'\]; the filter's parameters: \["),
        ([], "no names given"),
        ("step", "expected a list of parameter names, got the string 'step'"),
    ],
)
def test_bad_records_are_refused_by_name(record, match) -> None:
    pf = _filter()
    with pytest.raises(ValueError, match=match):
        OnlineLearner(
            pf, "ol_dpf", torch.optim.Adam(pf.parameters()), records=Recording(record_parameters=record)
        )


@pytest.mark.parametrize(
    ("interval", "steps_per_window", "passes"), [("step", 2, 2), ("step", 1, 1), ("pass", 1, 3)]
)
def test_scheduler_steps_counts_the_learners_scheduler_steps(interval, steps_per_window, passes) -> None:
    pf = _filter()
    optimizer = torch.optim.SGD(pf.parameters(), lr=0.0)
    counted = []
    schedule = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda k: counted.append(k) or 1.0)
    learner = OnlineLearner(
        pf,
        "ol_dpf",
        optimizer,
        window_length=WINDOW,
        options=LearningOptions(
            steps_per_window=steps_per_window, lr_scheduler=schedule, scheduler_interval=interval
        ),
    )
    stream = _stream()
    learner.run(stream, passes=passes)
    expected = scheduler_steps(stream, WINDOW, steps_per_window, passes, interval)
    assert len(counted) - 1 == expected  # LambdaLR calls its function once when it is made
    assert expected == {"step": 4 * steps_per_window * passes, "pass": passes}[interval]
    assert scheduler_steps(STEPS, WINDOW, steps_per_window, passes, interval) == expected


@pytest.mark.parametrize(
    ("arguments", "match"),
    [
        ((0, 10), "stream length must be an integer >= 1, got 0"),
        ((100, 0), "window_length must be an integer >= 1"),
        ((100, 10, 1, 1, "epoch"), "scheduler_interval: expected one of 'step', 'pass', got 'epoch'"),
    ],
)
def test_scheduler_steps_refuses_bad_values_by_name(arguments, match) -> None:
    with pytest.raises(ValueError, match=match):
        scheduler_steps(*arguments)


def test_copies_of_a_series_are_laid_out_as_np_tile() -> None:
    series = np.array([[1.0, 2.0, np.nan, 4.0], [5.0, 6.0, 7.0, 8.0]])[..., None]  # (2, 4, 1)
    states = np.arange(8.0).reshape(2, 4, 1)
    stream = as_stream(series, states=states, copies=3)
    expected = as_stream(np.tile(series, (3, 1, 1)), states=np.tile(states, (3, 1, 1)))
    assert stream.batch_size == (6, 4)
    assert all(
        torch.equal(stream[key].nan_to_num(-1), expected[key].nan_to_num(-1))
        for key in ("observation", "state")
    )
    assert torch.equal(stream["state"][4], stream["state"][0])  # row k B + b is stream b
    with pytest.raises(ValueError, match="as_stream: copies must be an integer >= 1, got 0"):
        as_stream(series, copies=0)


def test_the_polyak_average_is_the_mean_of_the_later_windows() -> None:
    values = [{"a": torch.tensor([float(k), -float(k)]), "b": torch.tensor(2.0 * k)} for k in range(10)]
    result = OnlineResult(torch.empty(0), parameters=values)
    averaged = result.averaged_parameters(start=0.7)  # windows 7, 8 and 9
    torch.testing.assert_close(averaged["a"], torch.tensor([8.0, -8.0]))
    torch.testing.assert_close(averaged["b"], torch.tensor(16.0))
    torch.testing.assert_close(result.averaged_parameters(0.0)["b"], torch.tensor(9.0))
    with pytest.raises(ValueError, match=r"start: expected a fraction in \[0, 1\), got 1.0"):
        result.averaged_parameters(1.0)
    with pytest.raises(ValueError, match="no parameters were recorded"):
        OnlineResult(torch.empty(0)).averaged_parameters()


def test_the_decreasing_step_follows_its_formula_through_the_learner() -> None:
    """Through ``OnlineLearner``: after window ``k`` the rate is ``lr (1 + k / 4) ** -0.6``."""
    pf = _filter()
    optimizer = make_optimizer(pf.parameters(), "adam", lr=0.01)
    rates = []
    learner = OnlineLearner(
        pf,
        "ol_dpf",
        optimizer,
        window_length=5,
        options=LearningOptions(lr_scheduler=decreasing_step(optimizer, scale=4.0, decay=0.6)),
        plugins=[AfterEachStep(lambda learner, k: rates.append(optimizer.param_groups[0]["lr"]))],
    )
    learner.run(_stream(), generator=torch.Generator().manual_seed(0))  # 7 windows
    expected = [0.01 * (1 + k / 4.0) ** -0.6 for k in range(1, 8)]
    assert rates == pytest.approx(expected, rel=1e-12)
    with pytest.raises(ValueError, match="scale: expected a positive"):
        decreasing_step(optimizer, scale=0.0)
