"""Hand-written forward and backward passes for the ensemble tanh MLPs of the flows.

Every network of an NF-DPF is a small :class:`~oldpf_td.modules.nets.MLP`: ``E`` members,
inputs of a few coordinates, hidden layers of 32 tanh units, outputs of a few coordinates.
At pre-training sizes (50 members x 200 rows each) its time goes to three things that the
layer-by-layer modules and autograd's generic formulas do slowly on CPU
(``benchmarks/mlp_kernels.py``, ``docs/speed.md``):

* batched matrix products whose result is narrow (a few columns) or whose contraction runs
  over the rows (a weight's gradient), 2-4 times faster as the transposed problem
  ``(B^T A^T)^T``, which is the same product summed in another order;
* ``tanh``, which on CPUs without fast transcendental kernels costs 3-4 times a sigmoid:
  with ``tanh(z) = 2 sigmoid(2z) - 1`` each hidden layer keeps its sigmoids ``s`` and the
  next layer ``W (2 s - 1) + b`` is computed as ``2 W s + (b - W 1)`` (the doublings are
  exact, ``alpha`` of the products), so no pass converts ``s`` to ``tanh``;
* the many small autograd nodes of a layer (bias additions, transposes, views): the MLP is
  one node whose backward is written out (``tanh' = 4 s (1 - s)``, powers of two applied to
  the narrow results).

Its values equal the layer-by-layer ones to float tolerance, not to the bit
(``tests/test_mlp_kernels.py`` checks them against float64 layers and finite differences).
It gives first derivatives only: a second backward through it (``create_graph=True``) raises.

The choice is process-wide: ``"reference"`` (the default: the layer-by-layer modules, the
arithmetic every committed result was computed with, to the bit) or ``"fast"`` (these passes,
for MLP inputs of at least ``MIN_ROWS`` rows; smaller ones run layer by layer, which is
faster there): :func:`set_network_kernels`, the :func:`network_kernels` context manager, or
``network_kernels`` in a run config (``configs/runtime/default.yaml``).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Sequence

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

__all__ = ["KERNELS", "MIN_ROWS", "network_kernels", "set_network_kernels", "tanh_mlp", "uses_fast_kernels"]

#: The kernel choices: the hand-written passes, or the modules' layer-by-layer arithmetic.
KERNELS = ("fast", "reference")

#: The fewest input rows (all members together) the fast kernels take; below it the
#: layer-by-layer modules are faster (``benchmarks/mlp_kernels.py``: forward and backward at
#: 1 x 100, 1 x 1,000 and 5 x 100 rows the hand-written passes cost more, at 10 x 1,000 less).
MIN_ROWS = 2048

_choice = {"kernels": "reference"}


def set_network_kernels(kernels: str) -> str:
    """Choose the MLP kernels for this process; returns the previous choice.

    Args:
        kernels: one of :data:`KERNELS`.

    >>> previous = set_network_kernels("reference")
    >>> uses_fast_kernels()
    False
    >>> set_network_kernels(previous)
    'reference'
    """
    if kernels not in KERNELS:
        raise ValueError(f"network kernels must be one of {list(KERNELS)}, got {kernels!r}")
    previous, _choice["kernels"] = _choice["kernels"], kernels
    return previous


@contextlib.contextmanager
def network_kernels(kernels: str) -> Iterator[None]:
    """Use ``kernels`` inside the block (see :func:`set_network_kernels`).

    Args:
        kernels: one of :data:`KERNELS`.

    >>> with network_kernels("reference"):
    ...     uses_fast_kernels()
    False
    """
    previous = set_network_kernels(kernels)
    try:
        yield
    finally:
        set_network_kernels(previous)


def uses_fast_kernels() -> bool:
    """Whether :class:`~oldpf_td.modules.nets.MLP` runs through :func:`tanh_mlp`."""
    return _choice["kernels"] == "fast"


def _forward(
    x: Tensor, shift: Tensor, weights: Sequence[Tensor], biases: Sequence[Tensor]
) -> tuple[Tensor, list[Tensor]]:
    """The tanh MLP's output and its hidden sigmoids ``s`` (``tanh = 2 s - 1``); see :func:`tanh_mlp`.

    With ``tanh(z) = 2 sigmoid(2z) - 1``, a hidden layer's sigmoid takes ``2 z``, and a layer
    ``W h + b`` of ``h = 2 s - 1`` is ``2 W s + (b - W 1)``: the doublings are exact in
    floating point (``alpha`` of the products), so only the folded biases round anew.
    """
    members, rows, _ = x.shape
    groups = shift.shape[1]
    pre = torch.bmm(x, weights[0].mT)
    blocks = pre.view(members, groups, rows // groups, -1)
    torch.add(2.0 * shift.unsqueeze(2), blocks, alpha=2.0, out=blocks)
    hidden = [pre.sigmoid_()]
    for weight, bias in zip(weights[1:-1], biases[:-1], strict=True):
        pre = torch.bmm(hidden[-1], weight.mT)
        torch.add(2.0 * _folded(bias, weight).unsqueeze(1), pre, alpha=4.0, out=pre)
        hidden.append(pre.sigmoid_())
    # A narrow output: the transposed product, ``(W s^T)^T``, is the fast layout.
    folded = _folded(biases[-1], weights[-1]).unsqueeze(-1)
    out = torch.baddbmm(folded, weights[-1], hidden[-1].mT, alpha=2.0)
    return out.mT.contiguous(), hidden


def _folded(bias: Tensor, weight: Tensor) -> Tensor:
    """``b - W 1``: the bias of a layer ``W h + b`` written on ``s = (h + 1) / 2``."""
    return bias - weight.sum(-1)


class _TanhMLP(torch.autograd.Function):
    """:func:`_forward` as one autograd node, its backward written out.

    The gradient with respect to a pre-activation ``z`` is ``c * sigmoid_backward(., s)``,
    ``tanh'(z) = 4 s (1 - s)``; the powers of two ``c`` are carried and applied to the
    narrow products (weights' gradients, the input's), not to the wide hidden tensors.
    """

    @staticmethod
    def forward(ctx, x: Tensor, shift: Tensor, num_layers: int, *params: Tensor) -> Tensor:
        weights, biases = params[:num_layers], params[num_layers:]
        out, hidden = _forward(x, shift, weights, biases)
        ctx.groups = shift.shape[1]
        ctx.num_layers = num_layers
        ctx.save_for_backward(x, *weights, *hidden)
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, grad: Tensor) -> tuple[Tensor | None, ...]:
        num_layers = ctx.num_layers
        saved = ctx.saved_tensors
        x, weights, hidden = saved[0], saved[1 : num_layers + 1], saved[num_layers + 1 :]
        grad_weights: list[Tensor | None] = [None] * num_layers
        grad_biases: list[Tensor | None] = [None] * (num_layers - 2)
        grad_bias = grad.sum(1)
        grad_biases.append(grad_bias)
        # d/dW of W (2 s - 1): 2 g^T s - (g^T 1) 1^T.
        grad_weights[-1] = torch.baddbmm(grad_bias.unsqueeze(-1), grad.mT, hidden[-1], beta=-1.0, alpha=2.0)
        # ``grad_pre * scale`` is the gradient with respect to the layer's pre-activation z.
        grad_pre = torch.ops.aten.sigmoid_backward(torch.bmm(grad, weights[-1]), hidden[-1])
        scale = 4.0
        for layer in range(num_layers - 2, 0, -1):
            column_sums = grad_pre.sum(1)
            grad_biases[layer - 1] = scale * column_sums
            grad_weights[layer] = torch.baddbmm(
                column_sums.unsqueeze(-1), grad_pre.mT, hidden[layer - 1], beta=-scale, alpha=2.0 * scale
            )
            # Narrow results: the transposed product.
            back = torch.bmm(weights[layer].mT, grad_pre.mT).mT
            grad_pre = torch.ops.aten.sigmoid_backward(back, hidden[layer - 1])
            scale *= 4.0
        # Contractions over the rows and narrow results: the transposed products.
        grad_weights[0] = scale * torch.bmm(x.mT, grad_pre).mT
        members, rows, width = grad_pre.shape
        grad_shift = scale * grad_pre.view(members, ctx.groups, rows // ctx.groups, width).sum(2)
        grad_x = None
        if ctx.needs_input_grad[0]:
            grad_x = torch.bmm(scale * weights[0].mT, grad_pre.mT).mT
        return (grad_x, grad_shift, None, *grad_weights, *grad_biases)


def tanh_mlp(x: Tensor, shift: Tensor, weights: Sequence[Tensor], biases: Sequence[Tensor]) -> Tensor:
    """An ensemble MLP with tanh between its layers, forward and backward by hand.

    Args:
        x: ``(E, M, k)``, each member's ``M`` input rows.
        shift: ``(E, R, H)``, added to the first layer's product ``x W_0^T``: its row ``r``
            to the ``r``-th of ``R`` equal consecutive blocks of the ``M`` rows (the first
            layer's bias, ``R = 1``, or a context's share of the first layer plus the bias,
            one per context row).
        weights: ``W_0 .. W_L``, each ``(E, out, in)`` (at least two layers).
        biases: ``b_1 .. b_L``, each ``(E, out)`` (the first layer's is in ``shift``).

    Returns:
        ``(E, M, out_L)``.

    >>> from oldpf_td.modules.nets import MLP
    >>> mlp = MLP(3, 4, hidden=(32,), ensemble_size=2)
    >>> first, last = mlp[0], mlp[2]
    >>> x = torch.randn(2, 10, 3)
    >>> out = tanh_mlp(x, first.bias.unsqueeze(1), [first.weight, last.weight], [last.bias])
    >>> with network_kernels("reference"):
    ...     reference = mlp(x.reshape(20, 3)).reshape(2, 10, 4)
    >>> bool(torch.allclose(out, reference, atol=1e-6))
    True
    """
    if len(weights) < 2 or len(biases) != len(weights) - 1:
        raise ValueError(
            f"an MLP of L >= 2 layers needs L weights and L - 1 biases, got {len(weights)} and {len(biases)}"
        )
    if x.shape[1] % shift.shape[1]:
        raise ValueError(
            f"shift of shape {tuple(shift.shape)}: its {shift.shape[1]} rows must split the "
            f"{x.shape[1]} input rows of x (shape {tuple(x.shape)}) into equal blocks"
        )
    params = (x, shift, *weights, *biases)
    if torch.is_grad_enabled() and any(p.requires_grad for p in params):
        return _TanhMLP.apply(x, shift, len(weights), *weights, *biases)
    return _forward(x, shift, weights, biases)[0]
