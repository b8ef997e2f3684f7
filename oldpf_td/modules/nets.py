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
from collections.abc import Sequence

import torch
from torch import nn

__all__ = ["MLP", "EnsembleLinear", "ensemble_view", "member_parameter"]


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
        if x.shape[-1] != self.in_features:
            raise ValueError(f"expected last dimension {self.in_features}, got shape {tuple(x.shape)}")
        if self.ensemble_size is None:
            return nn.functional.linear(x, self.weight, self.bias)
        members = self.ensemble_size
        if x.dim() < 2 or x.shape[0] % members:
            raise ValueError(
                f"input of shape {tuple(x.shape)}: leading dimension must be a multiple of "
                f"the ensemble size {members}"
            )
        lead = x.shape[:-1]
        flat = x.reshape(members, -1, self.in_features)
        out = torch.baddbmm(self.bias.unsqueeze(1), flat, self.weight.transpose(1, 2))
        return out.reshape(*lead, self.out_features)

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
