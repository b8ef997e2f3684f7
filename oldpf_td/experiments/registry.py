"""The task registry, and each seed's simulated pre-training trajectories and online stream.

A task is one :class:`~oldpf_td.experiments.task_types.Task`: its simulator, its parameters by
stage, its prior, its filter builder, its reference filter and memoryless baseline, and whether
the online observation re-normalisation suits it. :func:`register_task` adds one, and a config
selects it by ``experiment.name``. Each built-in task is one folder of
:mod:`oldpf_td.experiments.tasks` whose ``task.py`` gathers its parts into its ``Task``; they are
registered at the bottom of this module.

No import cycle: a task's parts import the types from
:mod:`~oldpf_td.experiments.task_types` and the shared helpers, never this module; the data that
:func:`make_data` returns carry their task
(:attr:`~oldpf_td.experiments.task_types.ExperimentData.task`), so
:func:`~oldpf_td.experiments.filters_from_config.make_filter` and
:func:`~oldpf_td.experiments.baselines.baseline_errors` read the builder and the reference from
the data.

:func:`experiment_data` reads a run config; :func:`make_data` takes the experiment section
directly.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from tensordict import TensorDictBase

from oldpf_td.experiments.task_types import ExperimentData, Task
from oldpf_td.experiments.tasks.lgssm.task import LGSSM_TASK
from oldpf_td.experiments.tasks.tracking.task import TRACKING_TASK

__all__ = [
    "PRETRAIN_STAGES",
    "TASKS",
    "experiment_data",
    "get_task",
    "make_data",
    "register_task",
    "task_names",
]

#: Which model simulates the pre-training trajectories: ``pretrain`` (the protocol) or
#: ``online`` (the online model itself: a control without distribution shift).
PRETRAIN_STAGES = ("pretrain", "online")


#: The registered tasks by name (:func:`register_task`).
TASKS: dict[str, Task] = {}


def register_task(task: Task) -> Task:
    """Add ``task`` to the registry under its name (refusing a name already taken).

    A config then runs it with ``experiment.name=<task.name>`` (the ``experiment`` section is
    the task's own: :attr:`~oldpf_td.experiments.task_types.Task.params` reads it).

    Args:
        task: the task, registered under ``task.name``.

    Returns:
        ``task``.

    >>> {"lgssm", "tracking"} <= set(task_names())
    True
    >>> register_task(get_task("lgssm"))
    Traceback (most recent call last):
        ...
    ValueError: task 'lgssm' is already registered
    """
    if task.name in TASKS:
        raise ValueError(f"task {task.name!r} is already registered")
    TASKS[task.name] = task
    return task


def get_task(name: str) -> Task:
    """The registered task ``name``, or an error listing the known ones.

    Args:
        name: a registered task's name (see :func:`task_names`), as ``experiment.name``.

    >>> get_task("lgssm").name
    'lgssm'
    """
    if name not in TASKS:
        raise ValueError(f"unknown experiment {name!r}; known: {sorted(TASKS)}")
    return TASKS[name]


def task_names() -> tuple[str, ...]:
    """The registered tasks' names, in the order of registration.

    >>> task_names()[:2]
    ('tracking', 'lgssm')
    """
    return tuple(TASKS)


def _simulate(
    experiment: Any, seed: int, steps: int, trajectories: int, length: int, pretrain_stage: str = "pretrain"
) -> tuple[TensorDictBase, TensorDictBase]:
    task = get_task(experiment.name)
    generator = torch.Generator().manual_seed(seed)
    pretrain = task.simulate(
        task.params(experiment, pretrain_stage), trajectories, length, generator=generator
    )
    online = task.simulate(task.params(experiment, "online"), 1, steps, generator=generator)
    return pretrain, online


def make_data(
    experiment: Any,
    seeds: int | Sequence[int],
    steps: int,
    trajectories: int,
    length: int,
    pretrain_stage: str = "pretrain",
) -> ExperimentData:
    """Simulate each seed's pre-training set and online stream (of the task ``experiment.name``).

    ``pretrain_stage="online"`` simulates the pre-training trajectories from the online
    model instead of the pre-training one (:data:`PRETRAIN_STAGES`): a control without
    distribution shift. The online stream is the same either way (the simulators draw
    the same random numbers whatever the parameters).

    With several seeds the data are stacked member by member: pre-training
    ``[E * M, T0]`` (member ``k`` owns rows ``k*M .. (k+1)*M - 1``) and streams
    ``[E, T]``, ready for an ensemble of ``E`` filters in one pass. The initial
    particle box is spanned by all the seeds' pre-training states.

    >>> from types import SimpleNamespace
    >>> data = make_data(SimpleNamespace(name="lgssm", d=2, variant="code"), [0, 1], 30, 4, 5)
    >>> data.pretrain.batch_size, data.stream.batch_size
    (torch.Size([8, 5]), torch.Size([2, 30]))
    """
    if pretrain_stage not in PRETRAIN_STAGES:
        raise ValueError(
            f"pretrain_stage (pretrain.stage) must be one of {list(PRETRAIN_STAGES)}, got {pretrain_stage!r}"
        )
    seeds = [seeds] if isinstance(seeds, int) else list(seeds)
    pairs = [_simulate(experiment, seed, steps, trajectories, length, pretrain_stage) for seed in seeds]
    train = torch.cat([pair[0] for pair in pairs], 0)
    stream = torch.cat([pair[1] for pair in pairs], 0)
    task = get_task(experiment.name)
    prior = task.prior(train.get("state"))
    params = {stage: task.params(experiment, stage) for stage in ("pretrain", "online")}
    return ExperimentData(task, experiment.variant, train, stream, prior, len(seeds), params)


def experiment_data(cfg: Any, seeds: int | Sequence[int]) -> ExperimentData:
    """:func:`make_data` for a run config: its experiment, steps and ``pretrain`` section
    (``pretrain.stage``: which model simulates the pre-training set)."""
    pretrain = cfg.pretrain
    return make_data(cfg.experiment, seeds, cfg.steps, pretrain.trajectories, pretrain.length, pretrain.stage)


register_task(TRACKING_TASK)
register_task(LGSSM_TASK)
