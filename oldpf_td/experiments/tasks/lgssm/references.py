"""The linear Gaussian task's baselines: the Kalman filter of the true online model (exact), and
the least-squares inversion of each observation."""

from __future__ import annotations

import torch

from oldpf_td.data.kalman import kalman_filter
from oldpf_td.data.lgssm import lgssm_params
from oldpf_td.experiments.task_types import ExperimentData
from oldpf_td.online import step_errors

__all__ = ["invert_lgssm", "kalman_reference"]


def kalman_reference(
    data: ExperimentData, variant: str, particles: int, noise_inflation: float, window: int
) -> torch.Tensor:
    """The ``lgssm`` task's reference: the Kalman filter (float64) of the true online model
    (``particles``, ``noise_inflation`` and ``window`` unused)."""
    stream = data.stream
    d = stream.get("state").shape[-1]
    params = lgssm_params(d, "online", variant, dtype=torch.float64)
    result = kalman_filter(params, stream.get("observation").double())
    return step_errors(result.means, stream.get("state").double()).float()


def invert_lgssm(data: ExperimentData) -> torch.Tensor:
    """The ``lgssm`` task's inversion: the least-squares ``C^+ y`` of each observation."""
    emission = data.params["online"].emission.to(torch.float64)
    observation = data.stream.get("observation").to(torch.float64)
    return (observation @ torch.linalg.pinv(emission).mT).to(data.stream.get("state").dtype)
