"""Conditional normalising flows (RealNVP-style) with an optional ensemble dimension.

A flow is an invertible map ``x = f(z; c)`` of a ``d``-dimensional vector ``z``,
optionally conditioned on a context vector ``c``. Every flow here exposes

* ``forward(z, context) -> (x, log|det dx/dz|)``, and
* ``inverse(x, context) -> (z, log|det dz/dx|)``,

with ``z`` of shape ``(*batch, d)`` (any number of leading dimensions) and
log-determinants of shape ``batch``. The context has shape ``(*batch, c)`` or
one fewer batch dimension, ``(*batch[:-1], c)``, in which case it is shared by
all particles (see :func:`broadcast_context`).

All networks are :class:`~oldpf_td.modules.nets.MLP` instances, so every flow
accepts ``ensemble_size``: ``E`` independent copies of its parameters acting on
the rows of the leading batch dimension (see :mod:`oldpf_td.modules.nets`).

Scales are bounded: a raw log-scale ``r`` is mapped to
``s = log_scale_bound * tanh(r / log_scale_bound)``, so ``|s| <= log_scale_bound``
and ``exp(s)`` can neither overflow nor underflow, whatever the weights.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import torch
from torch import Tensor, nn

from oldpf_td.modules.nets import MLP, calls_directly, ensemble_view, member_parameter

__all__ = [
    "ConditionalAffineCoupling",
    "ConditionalElementwiseAffine",
    "Flow",
    "broadcast_context",
    "realnvp",
]


def broadcast_context(context: Tensor | None, like: Tensor) -> Tensor | None:
    """Broadcast a context tensor to the batch shape of ``like``.

    Args:
        context: ``None``, a tensor of shape ``(*batch, c)`` (returned as is), or
            of shape ``(*batch[:-1], c)``, which is shared over the last batch
            dimension (e.g. one context per stream for ``N`` particles).
        like: the tensor the context conditions, shape ``(*batch, d)``.

    Returns:
        ``None`` if ``context`` is ``None``, else a tensor (possibly an expanded
        view) of shape ``(*batch, c)``.

    Raises:
        ValueError: if the context's batch shape matches neither form.

    >>> broadcast_context(torch.zeros(4, 3), torch.zeros(4, 100, 5)).shape
    torch.Size([4, 100, 3])
    >>> broadcast_context(torch.zeros(4, 100, 3), torch.zeros(4, 100, 5)).shape
    torch.Size([4, 100, 3])
    >>> broadcast_context(None, torch.zeros(4, 5)) is None
    True
    """
    if context is None:
        return None
    batch = like.shape[:-1]
    cbatch = context.shape[:-1]
    if context.dim() >= 1:
        if cbatch == batch:
            return context
        if len(batch) >= 1 and cbatch == batch[:-1]:
            return context.unsqueeze(-2).expand(*batch, context.shape[-1])
    raise ValueError(
        f"context of shape {tuple(context.shape)} does not match input of shape {tuple(like.shape)}: "
        f"expected context shape ({', '.join(map(str, batch))}, c) or "
        f"({', '.join(map(str, batch[:-1]))}, c)"
    )


def _check_inputs(
    z: Tensor, context: Tensor | None, dim: int, context_dim: int, ensemble_size: int | None, name: str
) -> None:
    """Validate the event and context dimensions of a flow input."""
    if z.dim() < 1 or z.shape[-1] != dim:
        raise ValueError(f"{name}: expected input of shape (*batch, {dim}), got shape {tuple(z.shape)}")
    if ensemble_size is not None and z.dim() < 2:
        raise ValueError(
            f"{name}: an ensemble of size {ensemble_size} needs input of shape (B, ..., {dim}) with B a "
            f"multiple of {ensemble_size}, got shape {tuple(z.shape)}"
        )
    if context_dim == 0:
        if context is not None:
            raise ValueError(
                f"{name}: got a context of shape {tuple(context.shape)} but context_dim is 0 "
                f"(input shape {tuple(z.shape)})"
            )
    elif context is None:
        raise ValueError(
            f"{name}: expected a context of shape (*batch, {context_dim}) for input of shape "
            f"{tuple(z.shape)}, got None"
        )
    elif context.dim() < 1 or context.shape[-1] != context_dim:
        raise ValueError(
            f"{name}: expected context of shape (*batch, {context_dim}), got shape {tuple(context.shape)}"
        )


def _bound(raw: Tensor, inv_bound: Tensor, bound: Tensor) -> Tensor:
    """``bound * tanh(raw / bound)``: a smooth clamp to ``(-bound, bound)``.

    The bound and its inverse are precomputed 0-d tensors (buffers): multiplying by
    them is cheaper than by Python floats, which are wrapped into tensors per call.
    """
    return torch.tanh(raw * inv_bound) * bound


def _register_bound(module: nn.Module, log_scale_bound: float) -> None:
    """Store ``log_scale_bound``, its negative and its inverse as non-persistent 0-d buffers.

    The inverse maps use ``-s = tanh(r / b) * (-b)`` directly: negating the bound is
    exact, so this is ``-s`` bit for bit, one operation fewer than negating ``s``.
    """
    if not log_scale_bound > 0:
        raise ValueError(f"log_scale_bound must be positive, got {log_scale_bound}")
    module.register_buffer("_bound", torch.tensor(float(log_scale_bound)), persistent=False)
    module.register_buffer("_neg_bound", torch.tensor(-float(log_scale_bound)), persistent=False)
    module.register_buffer("_inv_bound", torch.tensor(1.0 / float(log_scale_bound)), persistent=False)


def _full_batch(log_det: Tensor, like: Tensor) -> Tensor:
    """``log_det`` broadcast to the batch shape of ``like`` (materialised), as is when it has it."""
    batch = like.shape[:-1]
    return log_det if log_det.shape == batch else log_det.expand(batch).contiguous()


def _bounded(module: nn.Module, raw: Tensor, negate: bool) -> Tensor:
    """``module``'s bounded log-scale ``s`` of ``raw``, or ``-s`` when ``negate``."""
    # The buffers are read from the dict: ``nn.Module.__getattr__`` costs about half
    # a microsecond a lookup, a measurable share of a filter step at small sizes.
    buffers = module._buffers
    return _bound(raw, buffers["_inv_bound"], buffers["_neg_bound" if negate else "_bound"])


class ConditionalAffineCoupling(nn.Module):
    """A RealNVP affine coupling block, optionally conditioned on a context.

    The ``d`` coordinates are split into two contiguous halves. With
    ``parity=0`` the first ``ceil(d / 2)`` coordinates are kept fixed and the
    remaining ``floor(d / 2)`` are transformed; ``parity=1`` keeps the last
    ``floor(d / 2)`` fixed and transforms the first ``ceil(d / 2)``. An MLP of the
    fixed part (concatenated with the context) gives a log-scale ``s`` and a
    shift ``t`` for the transformed part::

        x_fixed = z_fixed
        x_trans = z_trans * exp(s) + t,   s = b * tanh(r / b),   (r, t) = MLP([z_fixed, c])

    with ``b = log_scale_bound``, so ``|s| <= b`` and the block's
    ``|log det| <= (number of transformed dims) * b``.

    Args:
        dim: event dimension ``d`` (at least 2).
        context_dim: context width ``c`` (0: unconditional).
        hidden: hidden widths of the MLP.
        parity: 0 or 1, which half is transformed (alternate it when stacking).
        log_scale_bound: the bound ``b`` on each log-scale.
        ensemble_size: ``E`` independent parameter copies, or ``None``.
        identity_init: zero-initialise the MLP's last layer so that the block
            starts as exactly the identity.

    Raises:
        ValueError: if ``dim < 2`` (use :class:`ConditionalElementwiseAffine`).

    >>> block = ConditionalAffineCoupling(5, context_dim=3, identity_init=False)
    >>> z, c = torch.randn(2, 100, 5), torch.randn(2, 3)
    >>> x, logdet = block(z, c)
    >>> x.shape, logdet.shape
    (torch.Size([2, 100, 5]), torch.Size([2, 100]))
    >>> z2, inv_logdet = block.inverse(x, c)
    >>> torch.allclose(z2, z, atol=1e-5), torch.allclose(inv_logdet, -logdet, atol=1e-5)
    (True, True)
    """

    def __init__(
        self,
        dim: int,
        context_dim: int = 0,
        hidden: Sequence[int] = (32,),
        parity: int = 0,
        log_scale_bound: float = 3.0,
        ensemble_size: int | None = None,
        identity_init: bool = True,
    ) -> None:
        super().__init__()
        if dim < 2:
            raise ValueError(
                f"ConditionalAffineCoupling needs dim >= 2, got dim={dim}; "
                "use ConditionalElementwiseAffine for one-dimensional flows"
            )
        if parity not in (0, 1):
            raise ValueError(f"parity must be 0 or 1, got {parity}")
        if context_dim < 0:
            raise ValueError(f"context_dim must be >= 0, got {context_dim}")
        _register_bound(self, log_scale_bound)
        self.dim = dim
        self.context_dim = context_dim
        self.parity = parity
        self.log_scale_bound = float(log_scale_bound)
        self.ensemble_size = ensemble_size
        first = math.ceil(dim / 2)
        lower, upper = torch.arange(first), torch.arange(first, dim)
        fixed, trans = (lower, upper) if parity == 0 else (upper, lower)
        self.num_fixed = fixed.numel()
        self.num_transformed = trans.numel()
        self._halves = (first, dim - first)
        self._out_halves = (self.num_transformed, self.num_transformed)
        self.register_buffer("fixed_index", fixed, persistent=False)
        self.register_buffer("transformed_index", trans, persistent=False)
        self.net = MLP(
            self.num_fixed + context_dim,
            2 * self.num_transformed,
            hidden=hidden,
            ensemble_size=ensemble_size,
            zero_last=identity_init,
        )

    def _scale_shift(self, fixed: Tensor, context: Tensor | None, negate: bool) -> tuple[Tensor, Tensor]:
        """Bounded log-scale (negated if ``negate``) and shift for the transformed part.

        A context shared over the last batch dimension (one per stream for ``N``
        particles) enters through :meth:`MLP.forward_with_context`: its share of
        the first layer is computed once per context row, not once per particle.
        """
        net = self._modules["net"]
        if context is None:
            out = net(fixed)
        elif context.shape[:-1] == fixed.shape[:-1]:
            out = net(torch.cat((fixed, context), dim=-1))
        elif fixed.dim() >= 2 and context.shape[:-1] == fixed.shape[:-2]:
            out = net.forward_with_context(fixed, context)
        else:
            broadcast_context(context, fixed)  # raises, naming both shapes
            raise AssertionError("unreachable")
        raw, shift = out.split_with_sizes(self._out_halves, dim=-1)
        return _bounded(self, raw, negate), shift

    def _split(self, z: Tensor) -> tuple[Tensor, Tensor]:
        """The contiguous halves ``(z[..., :ceil(d/2)], z[..., ceil(d/2):])`` as views."""
        return z.split_with_sizes(self._halves, dim=-1)

    def _forward_half(self, fixed: Tensor, trans: Tensor, context: Tensor | None) -> tuple[Tensor, Tensor]:
        """The transformed half and the log-determinant, given the two halves of ``z``."""
        s, t = self._scale_shift(fixed, context, negate=False)
        return torch.addcmul(t, trans, torch.exp(s)), s.sum(-1)

    def _inverse_half(self, fixed: Tensor, trans: Tensor, context: Tensor | None) -> tuple[Tensor, Tensor]:
        """The inverted half and the inverse log-determinant, given the two halves of ``x``."""
        neg_s, t = self._scale_shift(fixed, context, negate=True)
        return (trans - t) * torch.exp(neg_s), neg_s.sum(-1)

    def _transform(self, z: Tensor, context: Tensor | None, inverse: bool) -> tuple[Tensor, Tensor]:
        _check_inputs(z, context, self.dim, self.context_dim, self.ensemble_size, type(self).__name__)
        lower, upper = self._split(z)
        step = self._inverse_half if inverse else self._forward_half
        # The halves are contiguous: parity 0 is [fixed, trans], parity 1 is [trans, fixed].
        if self.parity == 0:
            upper, log_det = step(lower, upper, context)
        else:
            lower, log_det = step(upper, lower, context)
        return torch.cat((lower, upper), dim=-1), log_det

    def forward(self, z: Tensor, context: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Map ``z`` to ``x``.

        Args:
            z: shape ``(*batch, dim)``.
            context: shape ``(*batch, context_dim)`` or ``(*batch[:-1], context_dim)``.

        Returns:
            ``(x, log|det dx/dz|)`` of shapes ``(*batch, dim)`` and ``batch``.
        """
        return self._transform(z, context, inverse=False)

    def inverse(self, x: Tensor, context: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Map ``x`` back to ``z``.

        Args:
            x: shape ``(*batch, dim)``.
            context: as in :meth:`forward`.

        Returns:
            ``(z, log|det dz/dx|)``; the log-determinant is minus the forward one at ``z``.
        """
        return self._transform(x, context, inverse=True)

    def extra_repr(self) -> str:
        return (
            f"dim={self.dim}, context_dim={self.context_dim}, parity={self.parity}, "
            f"log_scale_bound={self.log_scale_bound}, ensemble={self.ensemble_size}"
        )


class ConditionalElementwiseAffine(nn.Module):
    """An elementwise affine flow ``x = z * exp(s(c)) + t(c)``, for any ``dim`` (also 1).

    With ``context_dim > 0`` the log-scale and shift come from an MLP of the
    context (evaluated once per context row, before broadcasting over
    particles); with ``context_dim == 0`` they are free learnable parameters of
    shape ``(dim,)``, or ``(E, dim)`` for an ensemble. The log-scale is bounded
    as ``s = b * tanh(r / b)`` with ``b = log_scale_bound``.

    Args:
        dim: event dimension ``d``.
        context_dim: context width ``c`` (0: unconditional, free parameters).
        hidden: hidden widths of the context MLP (unused when ``context_dim == 0``).
        log_scale_bound: the bound ``b`` on each log-scale.
        ensemble_size: ``E`` independent parameter copies, or ``None``.
        identity_init: start as exactly the identity (zero last layer or zero
            parameters); otherwise the free parameters start small and random.

    >>> block = ConditionalElementwiseAffine(1, identity_init=False)
    >>> z = torch.randn(3, 10, 1)
    >>> x, logdet = block(z)
    >>> logdet.shape
    torch.Size([3, 10])
    >>> torch.allclose(block.inverse(x)[0], z, atol=1e-6)
    True
    """

    def __init__(
        self,
        dim: int,
        context_dim: int = 0,
        hidden: Sequence[int] = (32,),
        log_scale_bound: float = 3.0,
        ensemble_size: int | None = None,
        identity_init: bool = True,
    ) -> None:
        super().__init__()
        if dim < 1:
            raise ValueError(f"dim must be >= 1, got {dim}")
        if context_dim < 0:
            raise ValueError(f"context_dim must be >= 0, got {context_dim}")
        _register_bound(self, log_scale_bound)
        self.dim = dim
        self.context_dim = context_dim
        self.log_scale_bound = float(log_scale_bound)
        self.ensemble_size = ensemble_size
        self._out_halves = (dim, dim)
        self.net: MLP | None
        if context_dim > 0:
            self.net = MLP(
                context_dim, 2 * dim, hidden=hidden, ensemble_size=ensemble_size, zero_last=identity_init
            )
            self.register_parameter("raw_log_scale", None)
            self.register_parameter("shift", None)
        else:
            self.net = None
            self.raw_log_scale = member_parameter(torch.zeros(dim), ensemble_size)
            self.shift = member_parameter(torch.zeros(dim), ensemble_size)
            if not identity_init:
                with torch.no_grad():
                    self.raw_log_scale.normal_(0.0, 0.5)
                    self.shift.normal_(0.0, 0.5)

    def _scale_shift(self, z: Tensor, context: Tensor | None, negate: bool) -> tuple[Tensor, Tensor]:
        """Bounded log-scale (negated if ``negate``) and shift, broadcastable against ``z``."""
        net = self._modules.get("net")  # ``None`` (a plain attribute) when context_dim == 0
        if net is None:
            s = ensemble_view(self.raw_log_scale, self.ensemble_size, z, 1)
            t = ensemble_view(self.shift, self.ensemble_size, z, 1)
            return _bounded(self, s, negate), t
        assert context is not None
        batch, cbatch = z.shape[:-1], context.shape[:-1]
        if cbatch != batch and cbatch != batch[:-1]:
            broadcast_context(context, z)  # raises, naming the context's shape (not the MLP output's)
        out = broadcast_context(net(context), z)
        raw, shift = out.split_with_sizes(self._out_halves, dim=-1)
        return _bounded(self, raw, negate), shift

    def forward(self, z: Tensor, context: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Map ``z`` to ``x``; returns ``(x, log|det dx/dz|)`` (see :class:`ConditionalAffineCoupling`)."""
        _check_inputs(z, context, self.dim, self.context_dim, self.ensemble_size, type(self).__name__)
        s, t = self._scale_shift(z, context, negate=False)
        x = torch.addcmul(t, z, torch.exp(s))
        return x, _full_batch(s.sum(-1), z)

    def inverse(self, x: Tensor, context: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Map ``x`` back to ``z``; returns ``(z, log|det dz/dx|)``."""
        _check_inputs(x, context, self.dim, self.context_dim, self.ensemble_size, type(self).__name__)
        neg_s, t = self._scale_shift(x, context, negate=True)
        z = (x - t) * torch.exp(neg_s)
        return z, _full_batch(neg_s.sum(-1), x)

    def extra_repr(self) -> str:
        return (
            f"dim={self.dim}, context_dim={self.context_dim}, "
            f"log_scale_bound={self.log_scale_bound}, ensemble={self.ensemble_size}"
        )


class Flow(nn.Module):
    """A composition of flow blocks.

    ``forward`` applies the blocks in order and sums their log-determinants;
    ``inverse`` undoes them in reverse order. An empty flow is the identity with
    zero log-determinant.

    Args:
        blocks: modules with ``forward(z, context)`` and ``inverse(x, context)``
            both returning ``(output, log_det)``.

    >>> flow = Flow([ConditionalAffineCoupling(3, parity=p, identity_init=False) for p in (0, 1)])
    >>> z = torch.randn(4, 3)
    >>> x, logdet = flow(z)
    >>> z2, inv_logdet = flow.inverse(x)
    >>> torch.allclose(z2, z, atol=1e-5), torch.allclose(logdet + inv_logdet, torch.zeros(4), atol=1e-5)
    (True, True)
    >>> Flow([])(z)[1].shape
    torch.Size([4])
    """

    def __init__(self, blocks: Sequence[nn.Module]) -> None:
        super().__init__()
        self.blocks = nn.ModuleList(blocks)

    def forward(self, z: Tensor, context: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Map ``z`` to ``x``; returns ``(x, log|det dx/dz|)`` of shape ``z.shape[:-1]``."""
        if len(self.blocks) == 0:
            return z, z.new_zeros(z.shape[:-1])
        return self._run(self.blocks, z, context, inverse=False)

    def inverse(self, x: Tensor, context: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Map ``x`` back to ``z``; returns ``(z, log|det dz/dx|)`` of shape ``x.shape[:-1]``."""
        if len(self.blocks) == 0:
            return x, x.new_zeros(x.shape[:-1])
        return self._run(reversed(self.blocks), x, context, inverse=True)

    @staticmethod
    def _run(
        blocks: Iterable[nn.Module], z: Tensor, context: Tensor | None, inverse: bool
    ) -> tuple[Tensor, Tensor]:
        """Apply ``blocks`` in order, summing the log-determinants.

        Consecutive :class:`ConditionalAffineCoupling` blocks of the same
        dimension split their input at the same place, so a run of them passes
        the two halves from block to block and concatenates once at the end,
        instead of once per block (the values are the same).
        """
        logdet: Tensor | None = None
        halves: tuple[Tensor, Tensor] | None = None  # (lower, upper) of ``z`` inside a run of couplings
        for block in blocks:
            if _runs_on_halves(block, inverse) and (halves is None or block.dim == z.shape[-1]):
                _check_inputs(
                    z, context, block.dim, block.context_dim, block.ensemble_size, type(block).__name__
                )
                lower, upper = block._split(z) if halves is None else halves
                step = block._inverse_half if inverse else block._forward_half
                if block.parity == 0:
                    upper, ld = step(lower, upper, context)
                else:
                    lower, ld = step(upper, lower, context)
                halves = (lower, upper)
            else:
                if halves is not None:
                    z, halves = torch.cat(halves, dim=-1), None
                z, ld = block.inverse(z, context) if inverse else block(z, context)
            logdet = ld if logdet is None else logdet + ld
        if halves is not None:
            z = torch.cat(halves, dim=-1)
        assert logdet is not None
        return z, logdet


def _runs_on_halves(block: nn.Module, inverse: bool) -> bool:
    """Whether :class:`Flow` may run ``block`` on the halves of its input.

    Only plain :class:`ConditionalAffineCoupling` blocks (not subclasses, which
    may override the map) and, going forward, only when calling the block would
    just run its ``forward`` (no hooks; see :func:`~oldpf_td.modules.nets.calls_directly`).
    """
    return type(block) is ConditionalAffineCoupling and (inverse or calls_directly(block))


def realnvp(
    dim: int,
    context_dim: int = 0,
    num_blocks: int = 2,
    hidden: Sequence[int] = (32,),
    log_scale_bound: float = 3.0,
    ensemble_size: int | None = None,
    identity_init: bool = True,
) -> Flow:
    """A conditional RealNVP flow.

    For ``dim >= 2``: ``num_blocks`` :class:`ConditionalAffineCoupling` blocks of
    alternating parity (0, 1, 0, ...), so that every coordinate is transformed
    once two blocks are stacked. For ``dim == 1`` a coupling cannot split the
    coordinates, and the equivalent is ``num_blocks``
    :class:`ConditionalElementwiseAffine` blocks (context-dependent scale and
    shift when ``context_dim > 0``).

    Args:
        dim: event dimension.
        context_dim: context width (0: unconditional).
        num_blocks: number of blocks (0 gives the identity flow).
        hidden: hidden widths of each block's MLP.
        log_scale_bound: bound on each log-scale.
        ensemble_size: ``E`` independent parameter copies, or ``None``.
        identity_init: start every block (hence the flow) as the identity.

    >>> flow = realnvp(5, context_dim=3)
    >>> z = torch.randn(1, 100, 5)
    >>> x, logdet = flow(z, torch.randn(1, 3))
    >>> torch.equal(x, z), bool((logdet == 0).all())
    (True, True)
    >>> type(realnvp(1, num_blocks=3).blocks[0]).__name__
    'ConditionalElementwiseAffine'
    """
    if dim < 1:
        raise ValueError(f"dim must be >= 1, got {dim}")
    if num_blocks < 0:
        raise ValueError(f"num_blocks must be >= 0, got {num_blocks}")
    blocks: list[nn.Module]
    if dim == 1:
        blocks = [
            ConditionalElementwiseAffine(
                dim, context_dim, hidden, log_scale_bound, ensemble_size, identity_init
            )
            for _ in range(num_blocks)
        ]
    else:
        blocks = [
            ConditionalAffineCoupling(
                dim, context_dim, hidden, i % 2, log_scale_bound, ensemble_size, identity_init
            )
            for i in range(num_blocks)
        ]
    return Flow(blocks)


class NormalisedFlow(nn.Module):
    """A flow run in normalised coordinates: ``x = m + s * F((z - m) / s; c)``.

    Conjugating a flow by a fixed elementwise affine map keeps it a flow with
    the *same* log-determinant (the Jacobians of the normalisation and its
    inverse cancel), while the inner networks see inputs of order one.

    Args:
        flow: the inner flow.
        normaliser: a fixed affine map with ``shift`` ``m`` and ``scale`` ``s``
            (see :class:`oldpf_td.modules.maps.FixedAffine`).

    >>> from oldpf_td.modules.maps import FixedAffine
    >>> inner = realnvp(2, identity_init=False)
    >>> flow = NormalisedFlow(inner, FixedAffine(torch.zeros(2), 1e3 * torch.ones(2)))
    >>> z = 1e3 * torch.randn(4, 2)
    >>> x, logdet = flow(z)
    >>> z2, inv = flow.inverse(x)
    >>> bool(torch.allclose(z2, z, rtol=1e-4)), bool(torch.allclose(inv, -logdet, atol=1e-4))
    (True, True)
    """

    def __init__(self, flow: nn.Module, normaliser: nn.Module) -> None:
        super().__init__()
        self.flow = flow
        self.normaliser = normaliser

    def forward(self, z: Tensor, context: Tensor | None = None) -> tuple[Tensor, Tensor]:
        u, log_det = self.flow(self.normaliser(z), context)
        return self.normaliser.shift + self.normaliser.scale * u, log_det

    def inverse(self, x: Tensor, context: Tensor | None = None) -> tuple[Tensor, Tensor]:
        u, log_det = self.flow.inverse(self.normaliser(x), context)
        return self.normaliser.shift + self.normaliser.scale * u, log_det
