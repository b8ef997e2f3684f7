"""The linear Gaussian task: one :class:`~oldpf_td.experiments.task_types.Task` gathering its parts
(its settings and simulator are the library's, :mod:`oldpf_td.data.lgssm`)."""

from __future__ import annotations

from oldpf_td.data.lgssm import lgssm_params, simulate_lgssm
from oldpf_td.experiments.task_types import Task
from oldpf_td.experiments.tasks.lgssm.filter_builder import lgssm_task_filter
from oldpf_td.experiments.tasks.lgssm.references import invert_lgssm, kalman_reference
from oldpf_td.modules.priors import UniformBoxPrior

__all__ = ["LGSSM_TASK"]

#: The multivariate linear Gaussian task (registered by :mod:`oldpf_td.experiments.registry`).
LGSSM_TASK = Task(
    "lgssm",
    params=lambda experiment, stage: lgssm_params(experiment.d, stage, experiment.variant),
    simulate=simulate_lgssm,
    prior=UniformBoxPrior.from_states,
    filter_builder=lgssm_task_filter,
    reference=kalman_reference,
    exact_reference="reference_kalman",
    inversion=invert_lgssm,
    obs_norm=True,
)
