"""Gaussian noise terms shared by dynamics, proposals and measurement models.

:class:`DiagonalGaussianNoise` has a learnable (or fixed) per-dimension scale
whose logarithm is kept inside ``[min_log_scale, max_log_scale]`` by a smooth
reparameterisation (a sigmoid), so learned scales can neither collapse to zero
(NaN weights) nor explode. :class:`FullGaussianNoise` is a fixed full
covariance, for known models.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from oldpf_td.modules.nets import ensemble_view, member_parameter

__all__ = [
    "DiagonalGaussianNoise",
    "FullGaussianNoise",
    "pairwise_standard_normal_log_prob",
    "standard_normal_log_prob",
]

_LOG_2PI = math.log(2 * math.pi)


def pairwise_standard_normal_log_prob(u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``log N(u_i - v_j; 0, I)`` for every pair: ``u`` ``(..., N, d)``, ``v`` ``(..., M, d)`` give
    ``(..., N, M)``, through one matrix product (``|u|^2 + |v|^2 - 2 u v^T``) instead of N M
    differences.

    >>> u, v = torch.randn(2, 4, 3), torch.randn(2, 5, 3)
    >>> direct = standard_normal_log_prob(u.unsqueeze(-2) - v.unsqueeze(-3))
    >>> torch.allclose(pairwise_standard_normal_log_prob(u, v), direct, atol=1e-5)
    True
    """
    norms = u.square().sum(-1).unsqueeze(-1) + v.square().sum(-1).unsqueeze(-2)
    squared = norms - 2 * u @ v.transpose(-1, -2)
    return -0.5 * (squared + u.shape[-1] * _LOG_2PI)


def standard_normal_log_prob(z: torch.Tensor) -> torch.Tensor:
    """Log-density of ``N(0, I)`` summed over the last dimension.

    >>> round(standard_normal_log_prob(torch.zeros(1, 2)).item(), 4)
    -1.8379
    """
    return -0.5 * (z.square().sum(-1) + z.shape[-1] * _LOG_2PI)


class DiagonalGaussianNoise(nn.Module):
    """Zero-mean Gaussian noise with diagonal covariance ``diag(scale**2)``.

    The log-scale is ``lo + (hi - lo) * sigmoid(raw)``: smooth, bounded, and
    initialised exactly at ``scale``. A fixed inflation (:meth:`set_inflation`, a buffer, 1 by
    default) multiplies the scale on top: a filter can widen a learned noise that is too sharp
    for its particles without changing what was learned.

    Args:
        dim: event dimension.
        scale: initial scale, a float or a tensor of shape ``(dim,)``.
        learnable: whether the scale learns.
        min_log_scale: lower bound of the log-scale.
        max_log_scale: upper bound of the log-scale.
        ensemble_size: independent copies.

    >>> noise = DiagonalGaussianNoise(2, scale=0.5)
    >>> [round(v, 4) for v in noise.scale(torch.zeros(1, 2)).tolist()]
    [0.5, 0.5]
    """

    def __init__(
        self,
        dim: int,
        scale: float | torch.Tensor = 1.0,
        learnable: bool = True,
        min_log_scale: float = -9.0,
        max_log_scale: float = 8.0,
        ensemble_size: int | None = None,
    ) -> None:
        super().__init__()
        self.dim = dim
        self.lo, self.hi = float(min_log_scale), float(max_log_scale)
        self.ensemble_size = ensemble_size
        # A floating-point tensor scale keeps its precision (a known float64 model); a number
        # takes the default dtype.
        floating = isinstance(scale, torch.Tensor) and scale.is_floating_point()
        dtype = scale.dtype if floating else torch.get_default_dtype()
        log_scale = torch.log(torch.as_tensor(scale, dtype=dtype)).expand(dim).clone()
        if bool(((log_scale <= self.lo) | (log_scale >= self.hi)).any()):
            raise ValueError(f"scale {scale} outside the allowed range (exp({self.lo}), exp({self.hi}))")
        unit = (log_scale - self.lo) / (self.hi - self.lo)
        raw = torch.logit(unit)
        if learnable:
            self.raw = member_parameter(raw, ensemble_size)
        else:
            self.register_buffer("raw", raw)
            self.ensemble_size = None
        members = () if self.ensemble_size is None else (self.ensemble_size,)
        self.register_buffer("log_inflation", torch.zeros(*members, 1, dtype=dtype))

    def set_inflation(self, factor: float | torch.Tensor) -> None:
        """Multiply the scale by ``factor > 0``: one number, or one a member ``(E,)``.

        >>> noise = DiagonalGaussianNoise(2, scale=0.5)
        >>> noise.set_inflation(4.0)
        >>> [round(v, 4) for v in noise.scale(torch.zeros(1, 2)).tolist()]
        [2.0, 2.0]
        """
        factor = torch.as_tensor(factor, dtype=self.log_inflation.dtype, device=self.log_inflation.device)
        if not bool((factor > 0).all()) or not bool(torch.isfinite(factor).all()):
            raise ValueError(f"inflation factor must be finite and positive, got {factor.tolist()}")
        if factor.dim() > 0 and factor.numel() not in (1, self.log_inflation.numel()):
            raise ValueError(
                f"inflation factor: expected one value or one a member ({self.log_inflation.numel()}), "
                f"got shape {tuple(factor.shape)}"
            )
        log_factor = factor.log().reshape(-1)
        self.log_inflation.copy_(log_factor.reshape(-1, 1) if self.ensemble_size else log_factor)

    def member_log_scale(self) -> torch.Tensor:
        """The log-scale of each member, ``(E, dim)`` (``(1, dim)`` when shared).

        >>> DiagonalGaussianNoise(3, scale=1.0, ensemble_size=2).member_log_scale().shape
        torch.Size([2, 3])
        """
        return self._log_scale_value().reshape(-1, self.dim)

    def log_scale(self, like: torch.Tensor) -> torch.Tensor:
        """Log-scale broadcastable against ``like`` of shape ``(B, ..., dim)``."""
        return ensemble_view(self._log_scale_value(), self.ensemble_size, like, 1)

    def _log_scale_value(self) -> torch.Tensor:
        return self.lo + (self.hi - self.lo) * torch.sigmoid(self.raw) + self.log_inflation

    def scale(self, like: torch.Tensor) -> torch.Tensor:
        """Scale broadcastable against ``like``."""
        return self.log_scale(like).exp()

    def sample(self, like: torch.Tensor) -> torch.Tensor:
        """Reparameterised noise with the shape of ``like``."""
        return torch.randn_like(like) * self.scale(like)

    def log_prob(self, residual: torch.Tensor) -> torch.Tensor:
        """Log-density of ``residual``, summed over the last dimension."""
        log_scale = self.log_scale(residual)
        z = residual * torch.exp(-log_scale)
        return standard_normal_log_prob(z) - log_scale.sum(-1)

    def pairwise_log_prob(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        """``log_prob(a_i - b_j)`` for every pair ``(..., N, M)`` (see
        :func:`pairwise_standard_normal_log_prob`); the scale broadcasts against ``a``.

        >>> noise = DiagonalGaussianNoise(2, scale=0.5)
        >>> a, b = torch.randn(1, 3, 2), torch.randn(1, 4, 2)
        >>> pairs = noise.pairwise_log_prob(a, b)
        >>> torch.allclose(pairs[0, 1, 2], noise.log_prob(a[0, 1] - b[0, 2]), atol=1e-5)
        True
        """
        log_scale = self.log_scale(a)
        inverse_scale = torch.exp(-log_scale)
        pairs = pairwise_standard_normal_log_prob(a * inverse_scale, b * inverse_scale)
        return pairs - log_scale.sum(-1, keepdim=True)

    def sample_with_log_prob(self, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(residual, log_prob(residual))`` with ``residual = sample(like)`` (the same draw).

        The log-scale is computed once, and the density is that of the standard
        normal draw ``eps = residual / scale`` itself, which ``log_prob`` would
        recover only up to rounding.

        >>> noise = DiagonalGaussianNoise(2, scale=0.5)
        >>> r, lp = noise.sample_with_log_prob(torch.zeros(3, 2))
        >>> torch.allclose(lp, noise.log_prob(r))
        True
        """
        log_scale = self.log_scale(like)
        eps = torch.randn_like(like)
        return eps * log_scale.exp(), standard_normal_log_prob(eps) - log_scale.sum(-1)


def _inverse_lower(factor: torch.Tensor) -> torch.Tensor:
    """``L^{-1}`` of a lower-triangular ``L``, by one triangular solve against the identity."""
    eye = torch.eye(factor.shape[-1], dtype=factor.dtype, device=factor.device)
    return torch.linalg.solve_triangular(factor, eye, upper=False)


class FullGaussianNoise(nn.Module):
    """Fixed zero-mean Gaussian noise ``N(0, cov)`` with a full covariance.

    Args:
        cov: the covariance ``(d, d)``, positive definite.

    >>> noise = FullGaussianNoise(torch.eye(2))
    >>> round(noise.log_prob(torch.zeros(2)).item(), 4)
    -1.8379
    """

    def __init__(self, cov: torch.Tensor) -> None:
        super().__init__()
        if cov.dim() != 2 or cov.shape[0] != cov.shape[1]:
            raise ValueError(f"cov: expected a square matrix, got shape {tuple(cov.shape)}")
        self.dim = cov.shape[0]
        self.register_buffer("scale_tril", torch.linalg.cholesky(cov))
        self.register_buffer("half_log_det", self.scale_tril.diagonal().log().sum())

    def sample(self, like: torch.Tensor) -> torch.Tensor:
        return torch.randn_like(like) @ self.scale_tril.T

    def log_prob(self, residual: torch.Tensor) -> torch.Tensor:
        """Log-density of ``residual``, summed over the last dimension."""
        return standard_normal_log_prob(self.whiten(residual)) - self.half_log_det

    def whiten(self, residual: torch.Tensor) -> torch.Tensor:
        """``L^{-1} residual`` for each row, ``cov = L L^T``: one matrix product with the inverse
        factor, not one triangular solve per row."""
        return residual @ self._whitener().T

    def _whitener(self) -> torch.Tensor:
        """``L^{-1}``, solved once and kept while the factor is the same tensor, unchanged (a
        ``load_state_dict`` or a move to another device or dtype solves it again). Inside
        ``torch.compile`` (which cannot trace the cache's key) it is solved in the graph."""
        factor = self.scale_tril
        if torch.compiler.is_compiling():
            return _inverse_lower(factor)
        key = (factor.data_ptr(), factor._version, factor.dtype, factor.device)
        cached = getattr(self, "_whitener_cache", None)
        if cached is None or cached[0] != key:
            cached = (key, _inverse_lower(factor))
            self._whitener_cache = cached
        return cached[1]

    def pairwise_log_prob(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        """``log_prob(a_i - b_j)`` for every pair ``(..., N, M)``.

        >>> noise = FullGaussianNoise(torch.tensor([[1.0, 0.5], [0.5, 2.0]]))
        >>> a, b = torch.randn(1, 3, 2), torch.randn(1, 4, 2)
        >>> pairs = noise.pairwise_log_prob(a, b)
        >>> torch.allclose(pairs[0, 2, 1], noise.log_prob(a[0, 2] - b[0, 1]), atol=1e-5)
        True
        """
        return pairwise_standard_normal_log_prob(self.whiten(a), self.whiten(b)) - self.half_log_det
