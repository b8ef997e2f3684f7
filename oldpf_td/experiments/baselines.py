"""Baselines printed beside every learned filter, on the same streams.

A learned filter's error says little alone: on the tracking task a constant guess scores
about as well as the published filters (``docs/results/report.md``). :func:`baseline_errors`
gives, per seed and step:

- ``reference_N<n>``: the filter that knows the true online model (the exact Kalman filter
  on the linear Gaussian task; on tracking a bootstrap filter with ``n`` particles);
- ``observation_inversion``: the best memoryless estimate that knows the sensor: each
  observation inverted alone with the true sensor's constants, no dynamics, no filter (on
  tracking, :func:`~oldpf_td.experiments.tasks.tracking.simulator.invert_observations`; on the
  linear Gaussian task
  the least-squares ``C^+ y``). A filter that knows the sensor earns its dynamics only below it;
- ``constant_prior_mean``: the constant estimate at the initial distribution's mean (what a
  filter that never moves scores);
- ``constant_stream_mean*``: the constant at each stream's own mean state, which needs the
  whole trajectory, so it is not attainable (marked by the ``*``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch

from oldpf_td.experiments.task_types import ExperimentData
from oldpf_td.online import step_errors

__all__ = [
    "INVERSION",
    "STREAM_MEAN",
    "baseline_errors",
    "constant_errors",
    "inversion_errors",
    "optimal_reference_errors",
    "prior_mean",
]

#: The name of the unattainable stream-mean constant (the ``*`` marks it).
STREAM_MEAN = "constant_stream_mean*"
#: The name of the memoryless baseline (each observation inverted alone).
INVERSION = "observation_inversion"


def prior_mean(prior: torch.nn.Module) -> torch.Tensor:
    """The mean ``(d_x,)`` of a box or Gaussian prior.

    >>> from oldpf_td.modules.priors import UniformBoxPrior
    >>> prior_mean(UniformBoxPrior(torch.zeros(2), torch.tensor([2.0, 4.0]))).tolist()
    [1.0, 2.0]
    """
    if hasattr(prior, "low"):
        return (prior.low + prior.high) / 2
    if hasattr(prior, "mean"):
        return prior.mean
    raise ValueError(f"prior: expected a box (low, high) or a Gaussian (mean), got {type(prior).__name__}")


def optimal_reference_errors(
    data: ExperimentData, variant: str, particles: int, noise_inflation: float, window: int = 100
) -> torch.Tensor:
    """Per-step errors ``(E, T)`` of the optimal reference on each seed's stream.

    The Kalman filter (float64) for the linear Gaussian model; for tracking, a
    bootstrap filter with the true online model, ``particles`` particles and
    process noise inflated by ``noise_inflation``, started from the same box as
    the learned filters. Another task's is its :attr:`~oldpf_td.experiments.task_types.Task.reference`
    (read from ``data.task``).
    """
    reference = data.task.reference
    if reference is None:
        raise ValueError(f"no optimal reference for the task {data.name!r} (its Task has reference=None)")
    return reference(data, variant, particles, noise_inflation, window)


def inversion_errors(data: ExperimentData) -> dict[str, torch.Tensor]:
    """Per-step errors ``(E, T)`` of the memoryless inverted observation (see the module), under
    :data:`INVERSION`; empty for a task without an inversion.

    >>> from oldpf_td.experiments.config_schema import TrackingExperimentConfig
    >>> from oldpf_td.experiments.registry import make_data
    >>> data = make_data(TrackingExperimentConfig(variant="code"), [0, 1], 200, 4, 5)
    >>> errors = inversion_errors(data)[INVERSION]
    >>> errors.shape, 50 < errors.mean().item() < 400
    (torch.Size([2, 200]), True)
    """
    invert = data.task.inversion
    if invert is None:
        return {}
    return {INVERSION: step_errors(invert(data), data.stream.get("state"))}


def constant_errors(data: ExperimentData) -> dict[str, torch.Tensor]:
    """Per-step errors ``(E, T)`` of the two constant estimates (see the module)."""
    state = data.stream.get("state")
    mean = prior_mean(data.prior).to(state.dtype)
    return {
        "constant_prior_mean": step_errors(mean.expand_as(state), state),
        STREAM_MEAN: step_errors(state.mean(1, keepdim=True).expand_as(state), state),
    }


def baseline_errors(
    data: ExperimentData, variant: str, references: Sequence[Any] = ()
) -> dict[str, torch.Tensor]:
    """Per-step errors ``(E, T)`` of each baseline on ``data``'s streams (see the module).

    ``references`` lists ``{particles, noise_inflation}`` entries for the tracking reference
    filters; a task with an exact reference (:attr:`~oldpf_td.experiments.task_types.Task.exact_reference`:
    the linear Gaussian task's Kalman filter) has that one row whatever the list holds, as long
    as it is not empty.

    >>> from types import SimpleNamespace
    >>> from oldpf_td.experiments.registry import make_data
    >>> data = make_data(SimpleNamespace(name="lgssm", d=2, variant="code"), [0, 1], 30, 4, 5)
    >>> sorted(baseline_errors(data, "code", [{"particles": 100, "noise_inflation": 1.0}]))
    ['constant_prior_mean', 'constant_stream_mean*', 'observation_inversion', 'reference_kalman']
    """
    out: dict[str, torch.Tensor] = {}
    references = list(references)
    exact = data.task.exact_reference
    if exact is not None and references:
        out[exact] = optimal_reference_errors(data, variant, 0, 1.0)
    elif references:
        for reference in references:
            particles = int(reference["particles"])
            out[f"reference_N{particles}"] = optimal_reference_errors(
                data, variant, particles, float(reference["noise_inflation"])
            )
    return {**out, **inversion_errors(data), **constant_errors(data)}
