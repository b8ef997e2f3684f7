"""Measurement models ``p(y_t | x_t)``.

A measurement model offers ``log_prob(y, x)`` for an observation ``y`` of shape
``(B, d_y)`` and particles ``x`` of shape ``(B, N, d_x)``, returning ``(B, N)``.

- :class:`FlowMeasurement` is the paper's conditional normalising flow
  ``y = G(z; x)``, ``z ~ N(0, I)``, with an optional mean map (``G`` then starts
  from ``y = mean_map(x) + z``) and a fixed input normalisation.
- :class:`GaussianMeasurement` is ``y = mean_map(x) + noise``: learned or known.
"""

from __future__ import annotations

import torch
from torch import nn

from oldpf_td.modules.flows import Flow
from oldpf_td.modules.maps import FixedAffine, check_last_dim
from oldpf_td.modules.noise import standard_normal_log_prob

__all__ = ["FlowMeasurement", "GaussianMeasurement", "expand_observation"]


def expand_observation(y: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Broadcast ``y`` of shape ``(B, d_y)`` over the particles of ``x`` ``(B, N, d_x)``.

    >>> expand_observation(torch.zeros(2, 3), torch.zeros(2, 5, 4)).shape
    torch.Size([2, 5, 3])
    """
    if y.dim() == x.dim():
        return y
    return y.unsqueeze(-2).expand(*x.shape[:-1], y.shape[-1])


class FlowMeasurement(nn.Module):
    """Conditional-flow likelihood ``p(y|x) = p_Z(G^{-1}(y; x)) |det J_G|^{-1}``.

    The observation is first normalised by a fixed affine map (Jacobian
    accounted for), then the mean map's prediction is subtracted, then the
    conditional flow (context: ``state_encoder(x)``) is inverted.

    Args:
        state_dim: ``d_x``.
        obs_dim: ``d_y``.
        flow: the conditional flow over ``d_y`` with context the encoded state.
        mean_map: optional map from encoded state to normalised observation.
        state_encoder: map from state to flow context (default: identity).
        normaliser: fixed normalisation of ``y`` (default: none).

    >>> from oldpf_td.modules.flows import realnvp
    >>> m = FlowMeasurement(3, 2, realnvp(2, context_dim=3))
    >>> m.log_prob(torch.zeros(4, 2), torch.zeros(4, 10, 3)).shape
    torch.Size([4, 10])
    """

    def __init__(
        self,
        state_dim: int,
        obs_dim: int,
        flow: Flow,
        mean_map: nn.Module | None = None,
        state_encoder: nn.Module | None = None,
        normaliser: FixedAffine | None = None,
    ) -> None:
        super().__init__()
        self.obs_dim, self.state_dim = obs_dim, state_dim
        self.flow = flow
        self.mean_map = mean_map
        self.state_encoder = state_encoder
        self.normaliser = normaliser

    def log_prob(self, y: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        check_last_dim(y, self.obs_dim, "observation")
        check_last_dim(x, self.state_dim, "state")
        # One observation per stream: normalise it once and let the subtraction of
        # the per-particle mean broadcast it (the values are those of the expanded form).
        if y.dim() < x.dim():
            y = y.unsqueeze(-2)
        features = x if self.state_encoder is None else self.state_encoder(x)
        log_det = None
        if self.normaliser is not None:
            y = self.normaliser(y)
            log_det = self.normaliser.log_abs_det()
        if self.mean_map is not None:
            y = y - self.mean_map(features)
        if y.shape[:-1] != x.shape[:-1]:
            y = y.expand(*x.shape[:-1], y.shape[-1])
        z, log_det_inverse = self.flow.inverse(y, context=features)
        log_p = standard_normal_log_prob(z) + log_det_inverse
        return log_p if log_det is None else log_p + log_det


class GaussianMeasurement(nn.Module):
    """``y = mean_map(x) + noise``.

    Args:
        state_dim: ``d_x``.
        obs_dim: ``d_y``.
        mean_map: map ``(..., d_x) -> (..., d_y)`` (e.g. a fixed ``LinearMap``).
        noise: ``DiagonalGaussianNoise`` or ``FullGaussianNoise`` over ``d_y``.

    >>> from oldpf_td.modules.maps import LinearMap
    >>> from oldpf_td.modules.noise import FullGaussianNoise
    >>> m = GaussianMeasurement(2, 1, LinearMap(2, 1, torch.ones(1, 2)), FullGaussianNoise(torch.eye(1)))
    >>> m.log_prob(torch.zeros(3, 1), torch.zeros(3, 4, 2)).shape
    torch.Size([3, 4])
    """

    def __init__(self, state_dim: int, obs_dim: int, mean_map: nn.Module, noise: nn.Module) -> None:
        super().__init__()
        self.obs_dim, self.state_dim = obs_dim, state_dim
        self.mean_map = mean_map
        self.noise = noise

    def log_prob(self, y: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        check_last_dim(y, self.obs_dim, "observation")
        check_last_dim(x, self.state_dim, "state")
        return self.noise.log_prob(expand_observation(y, x) - self.mean_map(x))
