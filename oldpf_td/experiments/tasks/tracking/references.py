"""The tracking task's baselines: the bootstrap filter of the true online model, and each
observation inverted alone with the true sensor."""

from __future__ import annotations

import torch

from oldpf_td.data.windows import RollingWindows
from oldpf_td.experiments.baselines import prior_mean
from oldpf_td.experiments.task_types import ExperimentData
from oldpf_td.experiments.tasks.tracking.models import bootstrap_tracking_filter
from oldpf_td.experiments.tasks.tracking.simulator import invert_observations
from oldpf_td.online import step_errors

__all__ = ["invert_tracking", "true_tracking_reference"]


def true_tracking_reference(
    data: ExperimentData, variant: str, particles: int, noise_inflation: float, window: int
) -> torch.Tensor:
    """The ``tracking`` task's reference: a bootstrap filter with the true online model,
    ``particles`` particles, the process noise inflated by ``noise_inflation``, resampling
    every step, run ``window`` steps a call."""
    stream = data.stream
    pf = bootstrap_tracking_filter(
        data.params["online"], particles, data.prior, noise_inflation, ess_threshold=1.0  # every step
    )
    errors, state = [], None
    with torch.no_grad():
        for chunk in RollingWindows(stream, window):
            outputs, state = pf.filter(chunk, state)
            errors.append(step_errors(outputs.get("estimate"), chunk.get("state")))
    return torch.cat(errors, 1)


def invert_tracking(data: ExperimentData) -> torch.Tensor:
    """The ``tracking`` task's inversion: each bearing and range inverted alone with the true
    sensor (the first velocity at the prior's mean)."""
    first_velocity = prior_mean(data.prior)[2:4]
    return invert_observations(data.stream.get("observation"), data.params["online"], first_velocity)
