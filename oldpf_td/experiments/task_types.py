"""What a task is (:class:`Task`) and what it yields (:class:`ExperimentData`).

This module sits below the task registry (:mod:`oldpf_td.experiments.registry`) and below the
built-in tasks' parts (the folders of :mod:`oldpf_td.experiments.tasks`, and the helpers they
share in :mod:`~oldpf_td.experiments.filters_from_config` and
:mod:`~oldpf_td.experiments.baselines`): they import the two types from here, and the registry
imports each task's ``task.py`` to register it. The data carry their task
(:attr:`ExperimentData.task`), so the code that builds a filter or a reference for them reads it
there and never looks the registry up: one registry, and no import cycle.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import torch
from tensordict import TensorDictBase
from torch import nn

if TYPE_CHECKING:  # for the annotations only
    from oldpf_td.modules.filter import ParticleFilter

__all__ = ["ExperimentData", "FilterBuilder", "ReferenceErrors", "Task"]

#: ``builder(data, filter_cfg, num_particles, common) -> ParticleFilter``: the task's filter for
#: the ``filter`` config section; ``common`` holds the NF-DPF settings that
#: :func:`~oldpf_td.experiments.filters_from_config.make_filter` reads from the section (``resampler``, a
#: :class:`~oldpf_td.modules.resampling.Resampler`, ``ensemble_size``, ``hidden``, ...).
FilterBuilder = Callable[["ExperimentData", Any, int, dict[str, Any]], "ParticleFilter"]
#: ``reference(data, variant, particles, noise_inflation, window) -> errors (E, T)``: the
#: per-step errors of a filter that knows the true online model, on each seed's stream.
ReferenceErrors = Callable[["ExperimentData", str, int, float, int], torch.Tensor]


@dataclass(frozen=True)
class Task:
    """A task: everything that differs from one experiment to another, in one registration.

    :func:`~oldpf_td.experiments.registry.register_task` adds one to the registry; ``experiment.name`` in a
    config selects it.

    Attributes:
        name: the ``experiment.name`` that selects it.
        params: ``params(experiment, stage) -> parameters`` of the model at ``stage``
            (``pretrain`` or ``online``) for the experiment config section.
        simulate: ``simulate(params, trajectories, length, generator=...) -> TensorDict``
            of batch ``[trajectories, length]`` with ``state`` and ``observation``.
        prior: ``prior(states) -> module`` with ``sample(B, N)``, from the pre-training states.
        filter_builder: the task's filter for a ``filter`` config (:data:`FilterBuilder`).
        reference: the errors of the filter that knows the true online model
            (:data:`ReferenceErrors`), printed beside the learned filters; ``None``: none.
        exact_reference: the row name of an exact ``reference`` (one whatever the particles,
            e.g. a Kalman filter); ``None``: the reference is a particle filter, one row
            ``reference_N<particles>`` per ``baselines.references`` entry.
        inversion: ``inversion(data) -> states (E, T, d_x)``: each observation inverted alone
            with the true sensor (the memoryless baseline); ``None``: no such baseline.
        obs_norm: whether the online observation re-normalisation (``study.obs_norm``) makes
            sense for the task's observations (not for an angle).

    >>> from oldpf_td.experiments.registry import get_task
    >>> lgssm = get_task("lgssm")
    >>> lgssm.exact_reference, lgssm.obs_norm, get_task("tracking").exact_reference
    ('reference_kalman', True, None)
    """

    name: str
    params: Callable[[Any, str], Any]
    simulate: Callable[..., TensorDictBase]
    prior: Callable[[torch.Tensor], nn.Module]
    filter_builder: FilterBuilder
    reference: ReferenceErrors | None = None
    exact_reference: str | None = None
    inversion: Callable[[ExperimentData], torch.Tensor] | None = None
    obs_norm: bool = False

    def __post_init__(self) -> None:
        if self.exact_reference is not None and self.reference is None:
            raise ValueError(f"task {self.name!r}: exact_reference names a reference, but reference is None")


@dataclass
class ExperimentData:
    """Pre-training trajectories and the online stream of one seed (or of several, stacked)."""

    task: Task
    variant: str
    pretrain: TensorDictBase
    stream: TensorDictBase
    prior: nn.Module
    num_seeds: int = 1
    #: The task's model parameters by stage (``pretrain``, ``online``), as simulated.
    params: dict[str, Any] = field(default_factory=dict)

    @property
    def name(self) -> str:
        """The task's name (``experiment.name``)."""
        return self.task.name

    @property
    def ensemble_size(self) -> int | None:
        """``E`` for several seeds (one filter each, in one pass), ``None`` for one."""
        return self.num_seeds if self.num_seeds > 1 else None
