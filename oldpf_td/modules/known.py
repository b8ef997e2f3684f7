"""Known-model components: the true models of the experiments, built from the
same parts as the learned ones, so a classic particle filter with the true
model is one :func:`~oldpf_td.modules.filter.build_filter` call away.
"""

from __future__ import annotations

import torch

from oldpf_td.data.lgssm import LGSSMParams
from oldpf_td.modules.dynamics import FlowDynamics
from oldpf_td.modules.maps import LinearMap
from oldpf_td.modules.measurement import GaussianMeasurement
from oldpf_td.modules.noise import FullGaussianNoise
from oldpf_td.modules.priors import GaussianPrior

__all__ = [
    "identity_measurement",
    "linear_gaussian_dynamics",
    "linear_gaussian_measurement",
    "linear_gaussian_model",
    "random_walk_dynamics",
]


def linear_gaussian_dynamics(transition: torch.Tensor, transition_cov: torch.Tensor) -> FlowDynamics:
    """``x_t = A x_{t-1} + N(0, Q)`` with fixed ``A`` and ``Q``.

    Args:
        transition: ``A`` ``(d_x, d_x)``.
        transition_cov: ``Q`` ``(d_x, d_x)``, positive definite.

    >>> linear_gaussian_dynamics(torch.eye(2), torch.eye(2)).state_dim
    2
    """
    d = transition.shape[0]
    return FlowDynamics(d, LinearMap(d, d, transition, learnable=False), FullGaussianNoise(transition_cov))


def linear_gaussian_measurement(emission: torch.Tensor, emission_cov: torch.Tensor) -> GaussianMeasurement:
    """``y_t = C x_t + N(0, R)`` with fixed ``C`` and ``R``.

    Args:
        emission: ``C`` ``(d_y, d_x)``.
        emission_cov: ``R`` ``(d_y, d_y)``, positive definite.

    >>> linear_gaussian_measurement(torch.ones(1, 3), torch.eye(1)).obs_dim
    1
    """
    dy, dx = emission.shape
    return GaussianMeasurement(
        dx, dy, LinearMap(dx, dy, emission, learnable=False), FullGaussianNoise(emission_cov)
    )


def linear_gaussian_model(params: LGSSMParams) -> tuple[FlowDynamics, GaussianMeasurement, GaussianPrior]:
    """Dynamics, measurement and prior of a linear Gaussian state-space model.

    The prior is ``p(x_0) = N(initial_mean, initial_cov)``: the first observation is weighed
    at ``x_1 = A x_0 + w`` (``docs/model-protocol.md``, the prior).

    Args:
        params: the model's matrices (:class:`~oldpf_td.data.lgssm.LGSSMParams`).

    >>> from oldpf_td.data.lgssm import lgssm_params
    >>> dynamics, measurement, prior = linear_gaussian_model(lgssm_params(2))
    >>> measurement.obs_dim
    2
    """
    return (
        linear_gaussian_dynamics(params.transition, params.transition_cov),
        linear_gaussian_measurement(params.emission, params.emission_cov),
        GaussianPrior(params.initial_mean, params.initial_cov),
    )


def random_walk_dynamics(dim: int, scale: float = 1.0) -> FlowDynamics:
    """``x_t = x_{t-1} + N(0, scale**2 I)`` (handy in examples and tests)."""
    return linear_gaussian_dynamics(torch.eye(dim), scale**2 * torch.eye(dim))


def identity_measurement(dim: int, scale: float = 1.0) -> GaussianMeasurement:
    """``y_t = x_t + N(0, scale**2 I)``."""
    return linear_gaussian_measurement(torch.eye(dim), scale**2 * torch.eye(dim))
