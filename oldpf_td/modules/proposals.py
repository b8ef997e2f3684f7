"""Proposal distributions ``q(x_t | x_{t-1}, y_t)``.

A proposal offers ``sample(x_prev, y) -> (x, log_q)`` with reparameterised
samples and the exact log-density of each sample. The bootstrap proposal is
the dynamic model itself; the filter then skips the (cancelling) transition
and proposal densities.
"""

from __future__ import annotations

import torch
from torch import nn

from oldpf_td.modules.flows import Flow
from oldpf_td.modules.maps import check_last_dim
from oldpf_td.modules.measurement import expand_observation

__all__ = ["FlowProposal"]


class FlowProposal(nn.Module):
    """The NF-DPF proposal: ``x = F(x_hat; e(y))``, ``x_hat ~ h(. | x_{t-1}, y)``.

    The base ``h`` is ``N(base_mean([x_{t-1}, e(y)]), diag(scale**2))`` and ``F``
    is a conditional flow with context ``e(y)``, the encoded observation. Then
    ``log q(x) = log h(x_hat) - log|det dF/dx_hat|``.

    Args:
        state_dim: ``d_x``.
        obs_dim: ``d_y``.
        base_mean: map ``(..., d_x + d_e) -> (..., d_x)``.
        noise: the base noise over ``d_x``.
        flow: conditional flow over ``d_x`` with context width ``d_e`` (or ``None``).
        obs_encoder: map ``(..., d_y) -> (..., d_e)`` (default: identity, ``d_e = d_y``).

    >>> from oldpf_td.modules.maps import ResidualMLP
    >>> from oldpf_td.modules.noise import DiagonalGaussianNoise
    >>> from oldpf_td.modules.flows import realnvp
    >>> q = FlowProposal(2, 1, ResidualMLP(3, 2, linear_weight=torch.eye(2, 3)),
    ...                  DiagonalGaussianNoise(2), realnvp(2, context_dim=1))
    >>> x, log_q = q.sample(torch.zeros(4, 10, 2), torch.zeros(4, 1))
    >>> x.shape, log_q.shape
    (torch.Size([4, 10, 2]), torch.Size([4, 10]))
    """

    def __init__(
        self,
        state_dim: int,
        obs_dim: int,
        base_mean: nn.Module,
        noise: nn.Module,
        flow: Flow | None = None,
        obs_encoder: nn.Module | None = None,
    ) -> None:
        super().__init__()
        self.state_dim, self.obs_dim = state_dim, obs_dim
        self.base_mean = base_mean
        self.noise = noise
        self.flow = flow
        self.obs_encoder = obs_encoder

    def _context(self, y: torch.Tensor) -> torch.Tensor:
        return y if self.obs_encoder is None else self.obs_encoder(y)

    def _base_mean(self, x_prev: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        """``base_mean([x_prev, e(y)])``.

        The context is the same for all ``N`` particles of a stream: a base mean
        with ``forward_with_context`` (:class:`~oldpf_td.modules.maps.ResidualMLP`,
        :class:`~oldpf_td.modules.maps.Normalised`) takes it unexpanded and
        computes its share once per stream (equal up to floating-point rounding).
        """
        if context.dim() == x_prev.dim() - 1:
            forward_with_context = getattr(self.base_mean, "forward_with_context", None)
            if forward_with_context is not None:
                return forward_with_context(x_prev, context)
        return self.base_mean(torch.cat([x_prev, expand_observation(context, x_prev)], dim=-1))

    def _noise_with_log_prob(self, mean: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        sample_with_log_prob = getattr(self.noise, "sample_with_log_prob", None)
        if sample_with_log_prob is not None:
            return sample_with_log_prob(mean)
        residual = self.noise.sample(mean)
        return residual, self.noise.log_prob(residual)

    def sample(self, x_prev: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Draw one particle per ``x_prev`` row and its ``log q``."""
        check_last_dim(x_prev, self.state_dim, "previous state")
        check_last_dim(y, self.obs_dim, "observation")
        context = self._context(y)
        mean = self._base_mean(x_prev, context)
        residual, log_q = self._noise_with_log_prob(mean)
        base = mean + residual
        if self.flow is None:
            return base, log_q
        x, log_det = self.flow(base, context=context)
        return x, log_q - log_det

    def log_prob(self, x: torch.Tensor, x_prev: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """``log q(x | x_prev, y)`` by inverting the flow (an independent check)."""
        context = self._context(y)
        mean = self._base_mean(x_prev, context)
        if self.flow is None:
            return self.noise.log_prob(x - mean)
        base, log_det_inverse = self.flow.inverse(x, context=context)
        return self.noise.log_prob(base - mean) + log_det_inverse
