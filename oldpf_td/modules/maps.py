"""Deterministic maps used as means and encoders inside the models.

A *map* is a plain ``nn.Module`` taking a tensor of shape ``(..., in_dim)`` to
``(..., out_dim)``. Known structure (a fixed matrix, a fixed normalisation)
and learned structure (linear, residual MLP) fill the same slot, so any
component can be given as much of the true model as the user knows.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from oldpf_td.modules.nets import MLP, EnsembleLinear

__all__ = ["FixedAffine", "LinearMap", "ResidualMLP", "check_last_dim"]


def check_last_dim(x: torch.Tensor, dim: int, name: str) -> None:
    """Raise a ``ValueError`` unless ``x.shape[-1] == dim``.

    >>> check_last_dim(torch.zeros(2, 3), 3, "state")
    """
    if x.dim() == 0 or x.shape[-1] != dim:
        raise ValueError(f"{name}: expected last dimension {dim}, got shape {tuple(x.shape)}")


class LinearMap(nn.Module):
    """``x -> x W^T (+ b)``, learnable or fixed.

    Args:
        in_dim: input width.
        out_dim: output width.
        weight: initial (or fixed) weight of shape ``(out_dim, in_dim)``; default
            the identity when square, otherwise a random init.
        bias: add a learnable bias (zero initialised).
        learnable: if ``False`` the weight is a buffer (a known model).
        ensemble_size: independent copies, see :mod:`oldpf_td.modules.nets`.

    >>> m = LinearMap(2, 2, weight=2 * torch.eye(2), learnable=False)
    >>> m(torch.ones(3, 2))[0].tolist()
    [2.0, 2.0]
    """

    def __init__(
        self,
        in_dim: int,
        out_dim: int,
        weight: torch.Tensor | None = None,
        bias: bool = False,
        learnable: bool = True,
        ensemble_size: int | None = None,
    ) -> None:
        super().__init__()
        self.in_dim, self.out_dim = in_dim, out_dim
        self.layer = EnsembleLinear(in_dim, out_dim, ensemble_size)
        if weight is not None and weight.is_floating_point():
            self.layer.to(weight.dtype)  # a known float64 model keeps its precision
        if weight is None and in_dim == out_dim:
            weight = torch.eye(in_dim)
        with torch.no_grad():
            if weight is not None:
                if weight.shape != (out_dim, in_dim):
                    raise ValueError(f"weight: expected shape {(out_dim, in_dim)}, got {tuple(weight.shape)}")
                self.layer.weight.copy_(weight.to(self.layer.weight.dtype).expand_as(self.layer.weight))
            self.layer.bias.zero_()
        if not bias:
            self.layer.bias.requires_grad_(False)
        if not learnable:
            self.layer.weight.requires_grad_(False)
            self.layer.bias.requires_grad_(False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.layer(x)

    def forward_with_context(self, x: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        """``self(cat([x, c], -1))`` for a context ``c`` shared over ``x``'s last batch dimension.

        See :meth:`oldpf_td.modules.nets.EnsembleLinear.forward_with_context`.
        """
        return self.layer.forward_with_context(x, context)


class ResidualMLP(nn.Module):
    """``x -> L x + MLP(x)``: a linear part plus a nonlinear correction.

    The MLP's last layer starts at zero, so the map starts linear (the identity
    when square). The linear part may be fixed (known structure) or learned.

    Args:
        in_dim: input width.
        out_dim: output width.
        hidden: hidden widths of the correction MLP (empty: no correction).
        linear_weight: initial linear weight ``(out_dim, in_dim)``.
        learn_linear: whether the linear part learns.
        bias: add a learnable bias to the linear part.
        ensemble_size: independent copies.

    >>> m = ResidualMLP(3, 3, hidden=(8,))
    >>> x = torch.randn(4, 3)
    >>> torch.allclose(m(x), x)
    True
    """

    def __init__(
        self,
        in_dim: int,
        out_dim: int,
        hidden: Sequence[int] = (32,),
        linear_weight: torch.Tensor | None = None,
        learn_linear: bool = True,
        bias: bool = True,
        ensemble_size: int | None = None,
    ) -> None:
        super().__init__()
        self.linear = LinearMap(in_dim, out_dim, linear_weight, bias, learn_linear, ensemble_size)
        self.correction = (
            MLP(in_dim, out_dim, hidden, ensemble_size=ensemble_size, zero_last=True) if hidden else None
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.linear(x)
        if self.correction is not None:
            out = out + self.correction(x)
        return out

    def forward_with_context(self, x: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        """``self(cat([x, c], -1))`` for a context ``c`` of shape ``(*batch[:-1], k)``.

        The context is shared over ``x``'s last batch dimension (one observation
        for ``N`` particles); its share of the linear part and of the first
        layer is computed once per context row. Equal to the concatenated form
        up to floating-point rounding.

        >>> m = ResidualMLP(5, 3, hidden=(8,), linear_weight=torch.randn(3, 5))
        >>> x, c = torch.randn(2, 10, 3), torch.randn(2, 2)
        >>> joint = m(torch.cat([x, c.unsqueeze(-2).expand(2, 10, 2)], -1))
        >>> torch.allclose(m.forward_with_context(x, c), joint, atol=1e-5)
        True
        """
        out = self.linear.forward_with_context(x, context)
        if self.correction is not None:
            out = out + self.correction.forward_with_context(x, context)
        return out


class FixedAffine(nn.Module):
    """A fixed elementwise normalisation ``x -> (x - shift) / scale``.

    Use it to bring inputs of very different magnitudes (positions ~1e3, RSS
    ~-60 dB) to order one before a network, without learning the scale.

    >>> FixedAffine(torch.tensor([1.0]), torch.tensor([2.0]))(torch.tensor([5.0])).tolist()
    [2.0]
    """

    def __init__(self, shift: torch.Tensor, scale: torch.Tensor) -> None:
        super().__init__()
        if shift.shape != scale.shape:
            raise ValueError(f"shift {tuple(shift.shape)} and scale {tuple(scale.shape)} must match")
        if not bool((scale > 0).all()):
            raise ValueError("scale must be positive")
        self.register_buffer("shift", shift.clone())
        self.register_buffer("scale", scale.clone())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.shift) / self.scale

    def log_abs_det(self) -> torch.Tensor:
        """``log|det|`` of the map (a constant): ``-sum(log scale)``."""
        return -self.scale.log().sum()


class Normalised(nn.Module):
    """Run ``inner`` in normalised coordinates, optionally with a bounded output.

    ``x -> out_shift + out_scale * b(inner((x - in_shift) / in_scale))`` where
    ``b(u) = bound * tanh(u / bound)`` (or the identity when ``bound`` is ``None``).
    Normalising lets a generic network act on a state whose coordinates span
    very different magnitudes; the smooth bound keeps a learned dynamics mean
    from compounding without limit over thousands of steps (it caps the output
    at ``bound`` normalised units and is close to the identity well inside).

    >>> m = Normalised(nn.Identity(), FixedAffine(torch.tensor([1.0]), torch.tensor([10.0])))
    >>> m(torch.tensor([21.0])).tolist()
    [21.0]
    >>> bounded = Normalised(nn.Identity(), FixedAffine(torch.zeros(1), torch.ones(1)), bound=5.0)
    >>> round(bounded(torch.tensor([1e6])).item(), 4)
    5.0
    """

    def __init__(
        self,
        inner: nn.Module,
        normaliser: FixedAffine,
        out_normaliser: FixedAffine | None = None,
        bound: float | None = None,
    ) -> None:
        super().__init__()
        if bound is not None and bound <= 0:
            raise ValueError(f"bound must be positive, got {bound}")
        self.inner = inner
        self.normaliser = normaliser
        self.out_normaliser = normaliser if out_normaliser is None else out_normaliser
        self.bound = bound

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self._output(self.inner(self.normaliser(x)))

    def forward_with_context(self, x: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        """``self(cat([x, c], -1))`` for a context ``c`` shared over ``x``'s last batch dimension.

        When ``inner`` has ``forward_with_context`` (e.g. :class:`ResidualMLP`)
        and the input normaliser is a :class:`FixedAffine`, the two parts are
        normalised apart and the context is never expanded over the particles.

        >>> inner = ResidualMLP(3, 2, hidden=(4,), linear_weight=torch.randn(2, 3))
        >>> joint_norm = FixedAffine(torch.randn(3), torch.rand(3) + 1)
        >>> m = Normalised(inner, joint_norm, FixedAffine(torch.randn(2), torch.ones(2)), bound=5.0)
        >>> x, c = torch.randn(2, 6, 2), torch.randn(2, 1)
        >>> joint = m(torch.cat([x, c.unsqueeze(-2).expand(2, 6, 1)], -1))
        >>> torch.allclose(m.forward_with_context(x, c), joint, atol=1e-5)
        True
        """
        inner = getattr(self.inner, "forward_with_context", None)
        normaliser = self.normaliser
        if inner is None or type(normaliser) is not FixedAffine or context.dim() != x.dim() - 1:
            if context.dim() != x.dim():
                context = context.unsqueeze(-2).expand(*x.shape[:-1], context.shape[-1])
            return self(torch.cat([x, context], dim=-1))
        k = x.shape[-1]
        shift, scale = normaliser.shift, normaliser.scale
        return self._output(inner((x - shift[:k]) / scale[:k], (context - shift[k:]) / scale[k:]))

    def _output(self, u: torch.Tensor) -> torch.Tensor:
        out = self.out_normaliser
        if self.bound is not None:
            u = self.bound * torch.tanh(u / self.bound)
        return out.shift + out.scale * u
