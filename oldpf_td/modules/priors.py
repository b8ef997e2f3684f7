"""Initial distributions ``pi(x_0)`` for the particles.

A prior offers ``sample(batch_size, num_particles) -> (B, N, d_x)``.
"""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["GaussianPrior", "UniformBoxPrior"]


class UniformBoxPrior(nn.Module):
    """Uniform over the box ``[low, high]`` (per dimension).

    Args:
        low: the lower corner ``(d_x,)``.
        high: the upper corner ``(d_x,)``, at least ``low``.

    >>> prior = UniformBoxPrior(torch.zeros(2), torch.ones(2))
    >>> prior.sample(3, 4).shape
    torch.Size([3, 4, 2])
    """

    def __init__(self, low: torch.Tensor, high: torch.Tensor) -> None:
        super().__init__()
        if low.dim() != 1 or low.shape != high.shape:
            raise ValueError(f"low {tuple(low.shape)} and high {tuple(high.shape)} must be equal 1-D shapes")
        if not bool((high >= low).all()):
            raise ValueError("high must be >= low in every dimension")
        self.state_dim = low.shape[0]
        self.register_buffer("low", low.clone())
        self.register_buffer("high", high.clone())

    @classmethod
    def from_states(cls, states: torch.Tensor) -> UniformBoxPrior:
        """The box spanned by the per-dimension min and max of ``states`` ``(..., d_x)``.

        >>> UniformBoxPrior.from_states(torch.tensor([[0.0, 1.0], [2.0, -1.0]])).high.tolist()
        [2.0, 1.0]
        """
        flat = states.reshape(-1, states.shape[-1])
        return cls(flat.min(0).values, flat.max(0).values)

    def sample(self, batch_size: int, num_particles: int) -> torch.Tensor:
        u = torch.rand(
            batch_size, num_particles, self.state_dim, dtype=self.low.dtype, device=self.low.device
        )
        return self.low + (self.high - self.low) * u


class GaussianPrior(nn.Module):
    """``N(mean, cov)``: the prior ``p(x_0)`` of the state one step before the first observation.

    The filter draws ``x_0`` from it and propagates it through the dynamics before weighing the
    first observation at ``x_1`` (``docs/model-protocol.md``, the prior). ``mean`` and ``cov``
    are fixed (buffers, copied); a prior that learns, or shares parameters with the dynamics,
    is a module of one's own whose ``sample`` computes its draws from them (the protocol's
    prior section shows one).

    Args:
        mean: the mean ``(d_x,)``.
        cov: the covariance ``(d_x, d_x)``, positive definite.

    >>> GaussianPrior(torch.zeros(3), torch.eye(3)).sample(2, 5).shape
    torch.Size([2, 5, 3])
    """

    def __init__(self, mean: torch.Tensor, cov: torch.Tensor) -> None:
        super().__init__()
        if mean.dim() != 1 or cov.shape != (mean.shape[0], mean.shape[0]):
            raise ValueError(f"mean {tuple(mean.shape)} and cov {tuple(cov.shape)}: expected (d,) and (d, d)")
        self.state_dim = mean.shape[0]
        self.register_buffer("mean", mean.clone())
        self.register_buffer("scale_tril", torch.linalg.cholesky(cov))

    def sample(self, batch_size: int, num_particles: int) -> torch.Tensor:
        eps = torch.randn(
            batch_size, num_particles, self.state_dim, dtype=self.mean.dtype, device=self.mean.device
        )
        return self.mean + eps @ self.scale_tril.T
