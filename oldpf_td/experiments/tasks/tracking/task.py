"""The tracking task: one :class:`~oldpf_td.experiments.task_types.Task` gathering its parts."""

from __future__ import annotations

from oldpf_td.experiments.task_types import Task
from oldpf_td.experiments.tasks.tracking.filter_builder import tracking_task_filter
from oldpf_td.experiments.tasks.tracking.models import tracking_prior
from oldpf_td.experiments.tasks.tracking.references import invert_tracking, true_tracking_reference
from oldpf_td.experiments.tasks.tracking.simulator import simulate_tracking, tracking_params

__all__ = ["TRACKING_TASK"]

#: The maneuvering-target tracking task (registered by :mod:`oldpf_td.experiments.registry`).
TRACKING_TASK = Task(
    "tracking",
    params=lambda experiment, stage: tracking_params(
        stage,
        experiment.variant,
        float(experiment.pretrain_turn),
        float(experiment.online_turn),
    ),
    simulate=simulate_tracking,
    prior=tracking_prior,
    filter_builder=tracking_task_filter,
    reference=true_tracking_reference,
    inversion=invert_tracking,
)
