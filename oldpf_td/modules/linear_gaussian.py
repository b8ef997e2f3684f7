"""Known-model components: the true models of the experiments, built from the
same parts as the learned ones, so a classic particle filter with the true
model is one :func:`~oldpf_td.modules.filter.build_filter` call away.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from oldpf_td.modules.dynamics import FlowDynamics
from oldpf_td.modules.maps import LinearMap
from oldpf_td.modules.measurement import GaussianMeasurement
from oldpf_td.modules.noise import FullGaussianNoise
from oldpf_td.modules.priors import GaussianPrior

__all__ = [
    "LGSSMParams",
    "identity_measurement",
    "known_linear_gaussian",
    "linear_gaussian_dynamics",
    "linear_gaussian_measurement",
    "random_walk_dynamics",
]


def _check_square(name: str, value: torch.Tensor, size: int) -> None:
    if value.shape != (size, size):
        raise ValueError(f"{name}: expected shape ({size}, {size}), got {tuple(value.shape)}")


@dataclass(frozen=True)
class LGSSMParams:
    """Parameters of a linear Gaussian state-space model.

    Attributes:
        transition: ``A``, shape ``(dx, dx)``.
        transition_cov: ``Q``, the covariance of the process noise, shape ``(dx, dx)``.
        emission: ``C``, shape ``(dy, dx)``.
        emission_cov: ``R``, the covariance of the observation noise, shape ``(dy, dy)``.
        initial_mean: ``m0``, the mean of ``x_0``, shape ``(dx,)``.
        initial_cov: ``P0``, the covariance of ``x_0``, shape ``(dx, dx)``.

    All six tensors must share one floating dtype and one device.

    >>> p = LGSSMParams(torch.eye(2), torch.eye(2), torch.ones(1, 2), torch.eye(1),
    ...                 torch.zeros(2), torch.eye(2))
    >>> p.state_dim, p.obs_dim
    (2, 1)
    >>> p.to(dtype=torch.float64).transition.dtype
    torch.float64
    >>> LGSSMParams(torch.eye(2), torch.eye(3), torch.ones(1, 2), torch.eye(1),
    ...             torch.zeros(2), torch.eye(2))
    Traceback (most recent call last):
        ...
    ValueError: transition_cov: expected shape (2, 2), got (3, 3)
    """

    transition: torch.Tensor
    transition_cov: torch.Tensor
    emission: torch.Tensor
    emission_cov: torch.Tensor
    initial_mean: torch.Tensor
    initial_cov: torch.Tensor

    def __post_init__(self) -> None:
        names = ("transition", "transition_cov", "emission", "emission_cov", "initial_mean", "initial_cov")
        for name in names:
            value = getattr(self, name)
            if not isinstance(value, torch.Tensor):
                raise ValueError(f"{name}: expected a torch.Tensor, got {type(value).__name__}")
            if not value.is_floating_point():
                raise ValueError(f"{name}: expected a floating-point tensor, got dtype {value.dtype}")
        if self.transition.dim() != 2 or self.transition.shape[0] != self.transition.shape[1]:
            raise ValueError(f"transition: expected shape (dx, dx), got {tuple(self.transition.shape)}")
        dx = self.transition.shape[0]
        if self.emission.dim() != 2 or self.emission.shape[1] != dx:
            raise ValueError(f"emission: expected shape (dy, {dx}), got {tuple(self.emission.shape)}")
        dy = self.emission.shape[0]
        _check_square("transition_cov", self.transition_cov, dx)
        _check_square("emission_cov", self.emission_cov, dy)
        _check_square("initial_cov", self.initial_cov, dx)
        if self.initial_mean.shape != (dx,):
            raise ValueError(f"initial_mean: expected shape ({dx},), got {tuple(self.initial_mean.shape)}")
        dtypes = {getattr(self, n).dtype for n in names}
        devices = {getattr(self, n).device for n in names}
        if len(dtypes) != 1:
            raise ValueError(f"all parameters: expected one dtype, got {sorted(str(d) for d in dtypes)}")
        if len(devices) != 1:
            raise ValueError(f"all parameters: expected one device, got {sorted(str(d) for d in devices)}")

    @property
    def state_dim(self) -> int:
        """The state dimension ``dx``."""
        return self.transition.shape[0]

    @property
    def obs_dim(self) -> int:
        """The observation dimension ``dy``."""
        return self.emission.shape[0]

    @property
    def dtype(self) -> torch.dtype:
        """The dtype shared by all parameters."""
        return self.transition.dtype

    @property
    def device(self) -> torch.device:
        """The device shared by all parameters."""
        return self.transition.device

    def to(self, dtype: torch.dtype | None = None, device: torch.device | str | None = None) -> LGSSMParams:
        """A copy with every tensor cast to ``dtype`` and/or moved to ``device``."""
        return LGSSMParams(
            *(
                t.to(dtype=dtype, device=device)
                for t in (
                    self.transition,
                    self.transition_cov,
                    self.emission,
                    self.emission_cov,
                    self.initial_mean,
                    self.initial_cov,
                )
            )
        )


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


def known_linear_gaussian(params: LGSSMParams) -> tuple[FlowDynamics, GaussianMeasurement, GaussianPrior]:
    """Dynamics, measurement and prior of a linear Gaussian state-space model.

    The prior is ``p(x_0) = N(initial_mean, initial_cov)``: the first observation is weighed
    at ``x_1 = A x_0 + w`` (``docs/model-protocol.md``, the prior).

    Args:
        params: the model's matrices (:class:`~oldpf_td.data.lgssm.LGSSMParams`).

    >>> from oldpf_td.data.lgssm import lgssm_params
    >>> dynamics, measurement, prior = known_linear_gaussian(lgssm_params(2))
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
