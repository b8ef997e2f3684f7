"""Gaussian noise terms shared by dynamics, proposals and measurement models.

:class:`DiagonalGaussianNoise` has a learnable (or fixed) per-dimension scale
whose logarithm is, by default, learned itself (``parameterisation="log"``: unbounded, with a
guard against overflow); ``parameterisation="bounded"`` keeps it inside
``[min_log_scale, max_log_scale]`` by a smooth reparameterisation (a sigmoid), the paper's
network filters' setting. :class:`FullGaussianNoise` is a fixed full
covariance, for known models.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from oldpf_td.modules.nets import ensemble_view, member_parameter

__all__ = [
    "PARAMETERISATIONS",
    "DiagonalGaussianNoise",
    "FullGaussianNoise",
    "log_scale_limit",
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


#: The log-scale parameterisations of :class:`DiagonalGaussianNoise`.
PARAMETERISATIONS = ("bounded", "log")


def log_scale_limit(dtype: torch.dtype) -> float:
    """The largest ``|log-scale|`` whose variance ``exp(2 log-scale)`` and precision
    ``exp(-2 log-scale)`` are both finite in ``dtype``: ``log(finfo.max) / 2``.

    >>> round(log_scale_limit(torch.float32), 2), round(log_scale_limit(torch.float64), 2)
    (44.36, 354.89)
    """
    return 0.5 * math.log(torch.finfo(dtype).max)


def _check_log_scale(log_scale: torch.Tensor, what: str) -> None:
    """Refuse a log-scale that is NaN or whose variance or precision overflows its dtype."""
    limit = log_scale_limit(log_scale.dtype)
    if not bool(log_scale.detach().abs().le(limit).all()):
        worst = log_scale.detach().abs().nan_to_num(math.inf).max().item()
        raise FloatingPointError(
            f"{what}: a log-scale of magnitude {worst:.4g} is NaN or beyond {limit:.4g}, where "
            f"exp(2 log-scale) (the variance) or its inverse overflows {log_scale.dtype}; lower "
            "the learning rate, or clip the gradients"
        )


class DiagonalGaussianNoise(nn.Module):
    """Zero-mean Gaussian noise with diagonal covariance ``diag(scale**2)``.

    ``scale`` is always a standard deviation (``variance`` its square). Two parameterisations
    of the log-scale, both initialised exactly at ``scale`` (up to rounding):

    - ``"log"`` (the default): ``raw`` is the log-scale itself, unbounded, so that any positive
      scale can be learned (a variance of ``2.5e7`` in raw units too) at a learning rate that
      does not depend on where the scale sits. Its guard against overflow: every evaluation
      checks that ``|log-scale| <= log(finfo.max) / 2`` (:func:`log_scale_limit`: 44.4 in
      float32), where the variance and the precision are finite, and raises
      ``FloatingPointError`` otherwise (a NaN too). It never clamps. The check reads one value
      back (a device synchronisation) per evaluation, and is skipped inside ``torch.compile``.
    - ``"bounded"``: ``lo + (hi - lo) * sigmoid(raw)``, smooth and kept inside
      ``[min_log_scale, max_log_scale]`` (default ``[-9, 8]``), so a learned scale can neither
      collapse to zero (NaN weights) nor explode; the sigmoid also damps the effective learning
      rate near the bounds. The paper's network filters (:func:`~oldpf_td.modules.nfdpf.nf_dpf`)
      and the experiments' tables use it.

    In both, the parameter is ``raw`` (a buffer when not ``learnable``). A fixed inflation
    (:meth:`set_inflation`, a buffer, 1 by default) multiplies the scale on top: a filter can
    widen a learned noise that is too sharp for its particles without changing what was
    learned. :attr:`std`, :attr:`variance` and :attr:`covariance` read the values back.

    Args:
        dim: event dimension.
        scale: initial standard deviation: a float, a tensor of shape ``(dim,)``, or with
            ``ensemble_size=E`` one row per member, ``(E, dim)`` (default 1).
        learnable: whether the scale learns.
        min_log_scale: lower bound of the log-scale (``"bounded"`` only; default -9).
        max_log_scale: upper bound of the log-scale (``"bounded"`` only; default 8).
        ensemble_size: independent copies.
        parameterisation: ``"bounded"`` or ``"log"`` (see above).
        variance: the initial variance instead of ``scale`` (same shapes); give one of them.

    Raises:
        ValueError: a scale outside the bounds (``"bounded"``), not positive and finite
            (``"log"``), of a shape that fits neither ``(dim,)`` nor ``(E, dim)``; both
            ``scale`` and ``variance``; an unknown parameterisation; bounds with ``"log"``.

    >>> noise = DiagonalGaussianNoise(2, scale=0.5)
    >>> [round(v, 4) for v in noise.scale(torch.zeros(1, 2)).tolist()]
    [0.5, 0.5]
    >>> wide = DiagonalGaussianNoise(1, variance=2.5e7)
    >>> round(wide.variance.item() / 2.5e7, 4)
    1.0
    >>> members = DiagonalGaussianNoise(2, scale=torch.tensor([[0.1, 0.2], [1.0, 2.0]]), ensemble_size=2)
    >>> members.std.shape
    torch.Size([2, 2])
    """

    def __init__(
        self,
        dim: int,
        scale: float | torch.Tensor | None = None,
        learnable: bool = True,
        min_log_scale: float | None = None,
        max_log_scale: float | None = None,
        ensemble_size: int | None = None,
        parameterisation: str = "log",
        *,
        variance: float | torch.Tensor | None = None,
    ) -> None:
        super().__init__()
        if parameterisation not in PARAMETERISATIONS:
            raise ValueError(
                f"parameterisation: expected one of {', '.join(map(repr, PARAMETERISATIONS))}, "
                f"got {parameterisation!r}"
            )
        if parameterisation == "log" and (min_log_scale is not None or max_log_scale is not None):
            raise ValueError('min_log_scale and max_log_scale bound the "bounded" parameterisation only')
        if scale is not None and variance is not None:
            raise ValueError("give the initial scale (a standard deviation) or the variance, not both")
        self.dim = dim
        self.parameterisation = parameterisation
        self.lo = -9.0 if min_log_scale is None else float(min_log_scale)
        self.hi = 8.0 if max_log_scale is None else float(max_log_scale)
        self.ensemble_size = ensemble_size
        value = (1.0 if scale is None else scale) if variance is None else variance
        # A floating-point tensor scale keeps its precision (a known float64 model); a number
        # takes the default dtype.
        floating = isinstance(value, torch.Tensor) and value.is_floating_point()
        dtype = value.dtype if floating else torch.get_default_dtype()
        log_value = torch.log(torch.as_tensor(value, dtype=dtype))
        if variance is not None:
            log_value = 0.5 * log_value
        per_member = ensemble_size is not None and log_value.dim() == 2
        shape = (ensemble_size, dim) if per_member else (dim,)
        try:
            log_scale = log_value.expand(*shape).clone()
        except RuntimeError:
            members = "" if ensemble_size is None else f" or ({ensemble_size}, {dim})"
            raise ValueError(
                f"{'scale' if variance is None else 'variance'}: expected one value, ({dim},){members}, "
                f"got shape {tuple(log_value.shape)}"
            ) from None
        if parameterisation == "bounded":
            if bool(((log_scale <= self.lo) | (log_scale >= self.hi)).any()):
                raise ValueError(
                    f"scale {scale if variance is None else f'sqrt({variance})'} outside the allowed "
                    f"range (exp({self.lo}), exp({self.hi}))"
                )
            unit = (log_scale - self.lo) / (self.hi - self.lo)
            raw = torch.logit(unit)
        else:
            if not bool(torch.isfinite(log_scale).all()):
                name = "scale" if variance is None else "variance"
                raise ValueError(f"{name}: expected positive and finite values")
            _check_log_scale(log_scale, "initial scale")
            raw = log_scale
        if per_member:
            if learnable:
                self.raw = nn.Parameter(raw)
            else:
                self.register_buffer("raw", raw)
        elif learnable:
            self.raw = member_parameter(raw, ensemble_size)
        else:
            self.register_buffer("raw", raw)
            self.ensemble_size = None
        members = () if self.ensemble_size is None else (self.ensemble_size,)
        self.register_buffer("log_inflation", torch.zeros(*members, 1, dtype=dtype))

    @property
    def std(self) -> torch.Tensor:
        """The standard deviation each member draws with, inflation included: ``(dim,)``, or
        ``(E, dim)`` for an ensemble. A detached copy (no gradient; for a differentiable value
        use :meth:`member_log_scale`).

        >>> DiagonalGaussianNoise(2, scale=torch.tensor([0.5, 2.0])).std.round(decimals=4).tolist()
        [0.5, 2.0]
        """
        return self._readback().exp()

    @property
    def variance(self) -> torch.Tensor:
        """``std ** 2``, of the same shape; a detached copy.

        >>> DiagonalGaussianNoise(2, scale=0.5).variance.round(decimals=4).tolist()
        [0.25, 0.25]
        """
        return (2 * self._readback()).exp()

    @property
    def covariance(self) -> torch.Tensor:
        """``diag(variance)``: ``(dim, dim)``, or ``(E, dim, dim)`` for an ensemble; a detached copy.

        >>> DiagonalGaussianNoise(2, variance=4.0).covariance.round(decimals=4).tolist()
        [[4.0, 0.0], [0.0, 4.0]]
        """
        return torch.diag_embed(self.variance)

    def _readback(self) -> torch.Tensor:
        with torch.no_grad():
            log_scale = self.member_log_scale()
        return log_scale if self.ensemble_size is not None else log_scale[0]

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
        if self.parameterisation == "bounded":
            return self.lo + (self.hi - self.lo) * torch.sigmoid(self.raw) + self.log_inflation
        log_scale = self.raw + self.log_inflation
        if not torch.compiler.is_compiling():
            _check_log_scale(log_scale, "DiagonalGaussianNoise")
        return log_scale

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
