"""Small neural building blocks with an optional ensemble dimension.

Every learnable layer of the library can hold ``E`` independent copies of its
parameters (an *ensemble*). Inputs then carry a leading batch dimension ``B``
that is a multiple of ``E``: rows ``[k * B // E, (k + 1) * B // E)`` belong to
member ``k``. Because Adam and AdamW act elementwise, summing the members'
losses and taking one optimiser step trains the ``E`` members exactly as ``E``
separate runs would, in one vectorised pass (see ``docs`` on many streams).

With ``ensemble_size=None`` a layer is an ordinary shared layer.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterable, Sequence

import torch
from torch import nn
from torch.nn.modules.module import (
    _global_backward_hooks,
    _global_backward_pre_hooks,
    _global_forward_hooks,
    _global_forward_pre_hooks,
)

from oldpf_td.modules.mlp_kernels import MIN_ROWS, tanh_mlp, uses_fast_kernels

__all__ = ["MLP", "EnsembleLinear", "ensemble_view", "load_into_ensemble", "member_parameter"]


def ensemble_view(
    param: torch.Tensor, ensemble_size: int | None, like: torch.Tensor, event_dims: int
) -> torch.Tensor:
    """Reshape a parameter so that it broadcasts against ``like``.

    Args:
        param: a shared parameter of shape ``event_shape`` or an ensemble one of
            shape ``(E, *event_shape)``.
        ensemble_size: ``E`` or ``None`` for a shared parameter.
        like: the tensor the parameter acts on, shape ``(B, ..., *event_shape)``.
        event_dims: the number of trailing event dimensions of ``param``.

    Returns:
        A view of shape ``(E, B // E, 1, ..., 1, *event_shape)`` flattened back to
        ``(B, 1, ..., *event_shape)``, or ``param`` itself when shared.

    >>> p = torch.arange(2.0).reshape(2, 1)          # E=2 members, event (1,)
    >>> x = torch.zeros(4, 3, 1)                     # B=4 streams, 3 particles
    >>> ensemble_view(p, 2, x, 1)[:, 0, 0].tolist()
    [0.0, 0.0, 1.0, 1.0]
    """
    if ensemble_size is None:
        return param
    batch = like.shape[0]
    if batch % ensemble_size:
        raise ValueError(
            f"leading batch dimension {batch} is not a multiple of the ensemble size {ensemble_size}"
        )
    per_member = batch // ensemble_size
    event_shape = param.shape[1:]
    middle = like.dim() - 1 - event_dims
    view = param.reshape(ensemble_size, 1, *([1] * middle), *event_shape)
    view = view.expand(ensemble_size, per_member, *([1] * middle), *event_shape)
    return view.reshape(batch, *([1] * middle), *event_shape)


def member_parameter(init: torch.Tensor, ensemble_size: int | None) -> nn.Parameter:
    """A parameter initialised to ``init``, copied ``E`` times for an ensemble.

    >>> member_parameter(torch.zeros(3), 4).shape
    torch.Size([4, 3])
    """
    if ensemble_size is None:
        return nn.Parameter(init.clone())
    return nn.Parameter(init.unsqueeze(0).repeat(ensemble_size, *([1] * init.dim())).clone())


#: Below this output width an affine layer adds its bias after the matrix product.
#: CPU ``addmm`` first copies the bias broadcast over every row into the output,
#: which for narrow outputs costs several times the product itself (e.g. 6400
#: rows of width 4); the product followed by an add gives the same values.
_SEPARATE_BIAS_BELOW = 32


def _affine(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, out_features: int) -> torch.Tensor:
    """``x W^T + b`` (see ``_SEPARATE_BIAS_BELOW``)."""
    if out_features < _SEPARATE_BIAS_BELOW and x.dim() > 1:
        return nn.functional.linear(x, weight) + bias
    return nn.functional.linear(x, weight, bias)


def _batched_affine(
    flat: torch.Tensor, weight_t: torch.Tensor, bias: torch.Tensor, out_features: int
) -> torch.Tensor:
    """``flat @ weight_t + bias[:, None]`` for ``(E, M, in)``, ``(E, in, out)`` and ``(E, out)``."""
    if out_features < _SEPARATE_BIAS_BELOW:
        return torch.bmm(flat, weight_t) + bias.unsqueeze(1)
    return torch.baddbmm(bias.unsqueeze(1), flat, weight_t)


class EnsembleLinear(nn.Module):
    """An affine layer ``y = x W^T + b``, with ``E`` independent copies if asked.

    Args:
        in_features: input width.
        out_features: output width.
        ensemble_size: number of independent copies ``E`` (``None``: one shared).
        zero_init: start with zero weight and bias (used to start flows at the
            identity).

    >>> layer = EnsembleLinear(3, 2, ensemble_size=4)
    >>> layer(torch.randn(8, 5, 3)).shape
    torch.Size([8, 5, 2])
    """

    def __init__(
        self,
        in_features: int,
        out_features: int,
        ensemble_size: int | None = None,
        zero_init: bool = False,
    ) -> None:
        super().__init__()
        self.in_features = in_features
        self.out_features = out_features
        self.ensemble_size = ensemble_size
        shared = nn.Linear(in_features, out_features)
        weight, bias = shared.weight.detach(), shared.bias.detach()
        if zero_init:
            weight, bias = torch.zeros_like(weight), torch.zeros_like(bias)
        if ensemble_size is None:
            self.weight = nn.Parameter(weight.clone())
            self.bias = nn.Parameter(bias.clone())
        else:
            copies = [nn.Linear(in_features, out_features) for _ in range(ensemble_size)]
            w = torch.stack([c.weight.detach() for c in copies])
            b = torch.stack([c.bias.detach() for c in copies])
            if zero_init:
                w, b = torch.zeros_like(w), torch.zeros_like(b)
            self.weight = nn.Parameter(w)
            self.bias = nn.Parameter(b)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        self._check_input(x)
        weight, bias = self._weight_bias()
        if self.ensemble_size is None:
            return _affine(x, weight, bias, self.out_features)
        members = self.ensemble_size
        lead = x.shape[:-1]
        flat = x.reshape(members, -1, self.in_features)
        out = _batched_affine(flat, weight.transpose(1, 2), bias, self.out_features)
        return out.reshape(*lead, self.out_features)

    def _check_input(self, x: torch.Tensor) -> None:
        """Raise, naming the shape, unless ``x`` is ``(*batch, in)`` with ``batch[0]`` a multiple of ``E``."""
        if x.shape[-1] != self.in_features:
            raise ValueError(f"expected last dimension {self.in_features}, got shape {tuple(x.shape)}")
        members = self.ensemble_size
        if members is not None and (x.dim() < 2 or x.shape[0] % members):
            raise ValueError(
                f"input of shape {tuple(x.shape)}: leading dimension must be a multiple of "
                f"the ensemble size {members}"
            )

    def _weight_bias(self) -> tuple[torch.Tensor, torch.Tensor]:
        # Read from the parameter dict: ``nn.Module.__getattr__`` costs about half a
        # microsecond a lookup, a measurable share of a filter step at small sizes.
        params = self._parameters
        weight, bias = params.get("weight"), params.get("bias")
        if weight is None or bias is None:  # e.g. a parametrised weight
            return self.weight, self.bias
        return weight, bias

    def forward_with_context(self, x: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        """``self(cat([x, c], -1))`` where the context ``c`` is shared over ``x``'s last batch dimension.

        Args:
            x: shape ``(*batch, k)``.
            context: shape ``(*batch[:-1], in_features - k)``: one row for all of
                ``x``'s rows along ``batch[-1]`` (e.g. one observation for ``N`` particles).

        The weight is split into its ``x`` and context columns, so the context's
        share (with the bias) is computed once per context row and broadcast,
        instead of concatenating ``N`` copies of it. Equal to the concatenated
        form up to floating-point rounding.

        >>> layer = EnsembleLinear(5, 4, ensemble_size=2)
        >>> x, c = torch.randn(4, 10, 3), torch.randn(4, 2)
        >>> joint = layer(torch.cat([x, c.unsqueeze(-2).expand(4, 10, 2)], -1))
        >>> torch.allclose(layer.forward_with_context(x, c), joint, atol=1e-6)
        True
        """
        share = self._context_share(x, context)
        if share is None:
            # A context to broadcast, or one row for every member: the concatenated form.
            expanded = context.unsqueeze(-2).expand(*x.shape[:-1], context.shape[-1])
            return self(torch.cat([x, expanded], -1))
        weight, _ = self._weight_bias()
        k = x.shape[-1]
        if self.ensemble_size is None:
            return nn.functional.linear(x, weight[:, :k]) + share.unsqueeze(-2)
        flat = x.reshape(self.ensemble_size, -1, k)
        out = torch.bmm(flat, weight[:, :, :k].transpose(1, 2)).reshape(*x.shape[:-1], self.out_features)
        return out + share.unsqueeze(-2)

    def _context_share(self, x: torch.Tensor, context: torch.Tensor) -> torch.Tensor | None:
        """The context's share of the output with the bias, ``(*context.shape[:-1], out)``.

        ``None`` when the context is not one row per row of ``x.shape[:-1]`` (see
        :meth:`forward_with_context`); raises, naming both shapes, when they do not fit.
        """
        k = x.shape[-1]
        if context.dim() != x.dim() - 1 or k + context.shape[-1] != self.in_features:
            raise ValueError(
                f"input of shape {tuple(x.shape)} and shared context of shape {tuple(context.shape)}: "
                f"expected (*batch, k) and (*batch[:-1], {self.in_features} - k)"
            )
        members = self.ensemble_size
        if context.shape[:-1] != x.shape[:-2] or (members is not None and x.dim() < 3):
            return None
        weight, bias = self._weight_bias()
        if members is None:
            return nn.functional.linear(context, weight[:, k:], bias)
        if x.shape[0] % members:
            raise ValueError(
                f"input of shape {tuple(x.shape)}: leading dimension must be a multiple of "
                f"the ensemble size {members}"
            )
        flat_context = context.reshape(members, -1, context.shape[-1])
        share = torch.baddbmm(bias.unsqueeze(1), flat_context, weight[:, :, k:].transpose(1, 2))
        return share.reshape(*context.shape[:-1], self.out_features)

    def extra_repr(self) -> str:
        return f"in={self.in_features}, out={self.out_features}, ensemble={self.ensemble_size}"


class MLP(nn.Sequential):
    """A multilayer perceptron of :class:`EnsembleLinear` layers.

    Args:
        in_features: input width.
        out_features: output width.
        hidden: widths of the hidden layers (may be empty: one affine layer).
        activation: the activation class placed between layers.
        ensemble_size: see :class:`EnsembleLinear`.
        zero_last: initialise the last layer to zero (output starts at 0).

    >>> MLP(4, 2, hidden=(16, 16))(torch.randn(7, 4)).shape
    torch.Size([7, 2])
    """

    def __init__(
        self,
        in_features: int,
        out_features: int,
        hidden: Sequence[int] = (32,),
        activation: type[nn.Module] = nn.Tanh,
        ensemble_size: int | None = None,
        zero_last: bool = False,
    ) -> None:
        widths = [in_features, *hidden, out_features]
        layers: list[nn.Module] = []
        for i, (a, b) in enumerate(itertools.pairwise(widths)):
            last = i == len(widths) - 2
            layers.append(EnsembleLinear(a, b, ensemble_size, zero_init=last and zero_last))
            if not last:
                layers.append(activation())
        super().__init__(*layers)

    def forward_with_context(self, x: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        """``self(cat([x, c], -1))`` for a context ``c`` shared over ``x``'s last batch dimension.

        See :meth:`EnsembleLinear.forward_with_context`: only the first layer
        differs, its context share being computed once per context row.

        >>> mlp = MLP(5, 2, hidden=(8,))
        >>> x, c = torch.randn(3, 10, 3), torch.randn(3, 2)
        >>> joint = mlp(torch.cat([x, c.unsqueeze(-2).expand(3, 10, 2)], -1))
        >>> torch.allclose(mlp.forward_with_context(x, c), joint, atol=1e-6)
        True
        """
        affine = self._kernel_layers(x)
        if affine is not None:
            share = affine[0]._context_share(x, context)
            if share is not None:
                return _run_kernels(affine, x, share, context.shape[:-1])
        layers = iter(self._modules.values())
        return _run_layers(layers, next(layers).forward_with_context(x, context))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """The layers in order, as ``nn.Sequential`` (see :func:`_run_layers`).

        With the ``fast`` network kernels (:mod:`oldpf_td.modules.mlp_kernels`), a tanh MLP
        of plain :class:`EnsembleLinear` layers with no hooks runs as one hand-written pass.
        """
        affine = self._kernel_layers(x)
        if affine is None:
            return _run_layers(self._modules.values(), x)
        first = affine[0]
        first._check_input(x)
        return _run_kernels(affine, x, first._weight_bias()[1], ())

    def _kernel_layers(self, x: torch.Tensor) -> list[EnsembleLinear] | None:
        """The affine layers when :func:`~oldpf_td.modules.mlp_kernels.tanh_mlp` runs this MLP on ``x``.

        That is with the ``fast`` kernels, for at least ``MIN_ROWS`` input rows (fewer run
        faster layer by layer), and a tanh MLP of plain layers with no hooks.
        """
        if not uses_fast_kernels() or x.numel() < MIN_ROWS * x.shape[-1]:
            return None
        modules = list(self._modules.values())
        affine, activations = modules[0::2], modules[1::2]
        if len(affine) < 2 or len(activations) != len(affine) - 1:
            return None
        if not all(type(m) is EnsembleLinear and calls_directly(m) for m in affine):
            return None
        if not all(type(m) is nn.Tanh and calls_directly(m) for m in activations):
            return None
        return affine


def _run_kernels(
    affine: list[EnsembleLinear], x: torch.Tensor, share: torch.Tensor, context_batch: tuple[int, ...]
) -> torch.Tensor:
    """Run the layers ``affine`` (tanh between) through ``tanh_mlp``, in ``x``'s batch shape.

    ``share`` is the first layer's bias, or a context's share of it with the bias, of shape
    ``(*context_batch, out)``: one row per block of ``x``'s rows along its last batch dimension.
    """
    members = affine[0].ensemble_size or 1
    params = [layer._weight_bias() for layer in affine]
    weights = [weight for weight, _ in params]
    biases = [bias for _, bias in params[1:]]
    if affine[0].ensemble_size is None:
        weights = [weight.unsqueeze(0) for weight in weights]
        biases = [bias.unsqueeze(0) for bias in biases]
    k = x.shape[-1]
    if context_batch:
        weights[0] = weights[0][:, :, :k]
    flat = x.reshape(members, -1, k)
    shift = share.reshape(members, -1, share.shape[-1])
    out = tanh_mlp(flat, shift, weights, biases)
    return out.reshape(*x.shape[:-1], out.shape[-1])


def _run_layers(layers: Iterable[nn.Module], x: torch.Tensor) -> torch.Tensor:
    """Apply ``layers`` in order, each through its ``forward`` when :func:`calls_directly` allows."""
    for layer in layers:
        x = layer.forward(x) if calls_directly(layer) else layer(x)
    return x


def calls_directly(module: nn.Module) -> bool:
    """Whether calling ``module.forward`` is the same as calling ``module``.

    True when no hook (the module's or a global one) is registered, the module
    is not compiled and no trace is being recorded: ``nn.Module.__call__`` then
    only forwards, and its machinery costs about as much as a small layer's
    arithmetic.
    """
    return not (
        module._forward_hooks
        or module._forward_pre_hooks
        or module._backward_hooks
        or module._backward_pre_hooks
        or module._compiled_call_impl is not None
        or _global_forward_hooks
        or _global_forward_pre_hooks
        or _global_backward_hooks
        or _global_backward_pre_hooks
        or torch._C._get_tracing_state()
    )


def load_into_ensemble(ensemble: nn.Module, single: nn.Module) -> None:
    """Copy a stand-alone module's parameters and buffers into every member of its ensemble twin.

    ``ensemble`` must have been built like ``single`` but with ``ensemble_size=E``: each of
    its tensors has the single module's shape, or ``(E, *shape)`` (one copy per member).
    Use it to start ``E`` independent online learners from one pre-trained filter.

    >>> single, ensemble = EnsembleLinear(3, 2), EnsembleLinear(3, 2, ensemble_size=4)
    >>> load_into_ensemble(ensemble, single)
    >>> bool((ensemble.weight == single.weight).all())
    True
    """
    source = dict(single.named_parameters()) | dict(single.named_buffers())
    target = dict(ensemble.named_parameters()) | dict(ensemble.named_buffers())
    if source.keys() != target.keys():
        missing = sorted(source.keys() ^ target.keys())
        raise ValueError(f"the modules differ in their tensors: {missing}")
    with torch.no_grad():
        for name, value in source.items():
            destination = target[name]
            if destination.shape == value.shape:
                destination.copy_(value)
            elif destination.shape[1:] == value.shape:
                destination.copy_(value.unsqueeze(0).expand_as(destination))
            else:
                raise ValueError(
                    f"{name}: ensemble shape {tuple(destination.shape)} does not fit {tuple(value.shape)}"
                )
