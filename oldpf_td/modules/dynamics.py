"""Dynamic models ``p(x_t | x_{t-1})``.

A dynamic model offers ``sample(x_prev) -> x`` (reparameterised) and
``log_prob(x, x_prev)``. :class:`FlowDynamics` is the NF-DPF dynamic model:
a Gaussian base ``g`` around a mean map, pushed through a normalising flow
``T``; the density of a particle is evaluated by inverting ``T`` (change of
variables), so the flow really shapes the model.
"""

from __future__ import annotations

import torch
from torch import nn

from oldpf_td.modules.flows import Flow
from oldpf_td.modules.maps import check_last_dim

__all__ = ["FlowDynamics"]


class FlowDynamics(nn.Module):
    """``x_t = T(x_dot)``, ``x_dot ~ g = mean_map(x_{t-1}) + noise``.

    Args:
        state_dim: ``d_x``.
        mean_map: the base mean, a map ``(..., d_x) -> (..., d_x)``.
        noise: the base noise (``DiagonalGaussianNoise`` or ``FullGaussianNoise``).
        flow: the flow ``T``; ``None`` makes a Gaussian dynamic model.

    >>> from oldpf_td.modules.maps import LinearMap
    >>> from oldpf_td.modules.noise import DiagonalGaussianNoise
    >>> from oldpf_td.modules.flows import realnvp
    >>> dyn = FlowDynamics(2, LinearMap(2, 2), DiagonalGaussianNoise(2), realnvp(2))
    >>> x_prev = torch.zeros(1, 5, 2)
    >>> dyn.log_prob(dyn.sample(x_prev), x_prev).shape
    torch.Size([1, 5])
    """

    def __init__(
        self, state_dim: int, mean_map: nn.Module, noise: nn.Module, flow: Flow | None = None
    ) -> None:
        super().__init__()
        self.state_dim = state_dim
        self.mean_map = mean_map
        self.noise = noise
        self.flow = flow

    def sample(self, x_prev: torch.Tensor) -> torch.Tensor:
        """Draw ``x_t`` for each particle ``x_prev`` (gradients flow through)."""
        check_last_dim(x_prev, self.state_dim, "previous state")
        mean = self.mean_map(x_prev)
        base = mean + self.noise.sample(mean)
        if self.flow is None:
            return base
        return self.flow(base)[0]

    def sample_with_log_prob(self, x_prev: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Draw ``x_t`` and return its log-density, without inverting the flow."""
        check_last_dim(x_prev, self.state_dim, "previous state")
        mean = self.mean_map(x_prev)
        sample_with_log_prob = getattr(self.noise, "sample_with_log_prob", None)
        if sample_with_log_prob is not None:
            residual, log_prob = sample_with_log_prob(mean)
        else:
            residual = self.noise.sample(mean)
            log_prob = self.noise.log_prob(residual)
        base = mean + residual
        if self.flow is None:
            return base, log_prob
        x, log_det = self.flow(base)
        return x, log_prob - log_det

    def pairwise_log_prob(self, x: torch.Tensor, x_prev: torch.Tensor) -> torch.Tensor:
        """``log p(x_i | x_prev_j)`` for every pair: ``(B, N, d)`` and ``(B, M, d)`` give ``(B, N, M)``.

        ``out[b, i, j] = log p(x[b, i] | x_prev[b, j])``: the new particles on the middle axis,
        the previous ones on the last (the orientation the ``marginal`` gradient checks).

        ``T^{-1}`` does not depend on ``x_prev``: the flow runs on the ``N`` particles and the mean
        on the ``M`` previous ones, and only the Gaussian base density is evaluated per pair
        (one matrix product), for the ``marginal`` resampling gradient's mixture.

        >>> from oldpf_td.modules.maps import LinearMap
        >>> from oldpf_td.modules.noise import DiagonalGaussianNoise
        >>> from oldpf_td.modules.flows import realnvp
        >>> dyn = FlowDynamics(2, LinearMap(2, 2), DiagonalGaussianNoise(2), realnvp(2, identity_init=False))
        >>> x, x_prev = torch.randn(1, 3, 2), torch.randn(1, 4, 2)
        >>> direct = dyn.log_prob(x[:, 1:2].expand(1, 4, 2), x_prev)
        >>> torch.allclose(dyn.pairwise_log_prob(x, x_prev)[:, 1], direct, atol=1e-5)
        True
        """
        check_last_dim(x, self.state_dim, "state")
        if self.flow is None:
            return self.noise.pairwise_log_prob(x, self.mean_map(x_prev))
        base, log_det_inverse = self.flow.inverse(x)
        return self.noise.pairwise_log_prob(base, self.mean_map(x_prev)) + log_det_inverse.unsqueeze(-1)

    def log_prob(self, x: torch.Tensor, x_prev: torch.Tensor) -> torch.Tensor:
        """``log p(x | x_prev)`` by change of variables through ``T^{-1}``."""
        check_last_dim(x, self.state_dim, "state")
        if self.flow is None:
            return self.noise.log_prob(x - self.mean_map(x_prev))
        base, log_det_inverse = self.flow.inverse(x)
        return self.noise.log_prob(base - self.mean_map(x_prev)) + log_det_inverse
