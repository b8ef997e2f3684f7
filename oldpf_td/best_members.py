"""Each ensemble member's parameters at its lowest training loss, to return to at the end.

Pre-training can diverge: on some tracking seeds the supervised loss falls for a few steps,
then climbs to hundreds of times its lowest (``docs/results/tracking-diagnosis.md``).
:class:`BestMembers` remembers, member by member, the parameters (and the optimiser's
moments) with which each member scored its lowest loss so far, and :meth:`BestMembers.restore`
writes them back. With one epoch, each step's loss is measured on trajectories the filter has
not trained on yet, so the choice uses no data twice.
"""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["BestMembers"]


class BestMembers:
    """The parameters, and the optimiser's per-parameter moments, at each member's lowest loss.

    Args:
        parameters: the trained parameters. With ``ensemble_size``, each has the member axis
            first, as in a filter built with ``ensemble_size``.
        optimizer: its state tensors shaped like a parameter (Adam's moments) are kept with
            the parameter; scalar state (Adam's step count) is left as it ends.
        ensemble_size: the number of members ``E`` (``None``: one filter).

    >>> weight = nn.Parameter(torch.tensor([[1.0], [2.0]]))
    >>> best = BestMembers([weight], torch.optim.SGD([weight], lr=1.0), ensemble_size=2)
    >>> best.record(torch.tensor([5.0, 5.0]))   # both members' lowest so far
    >>> weight.data += 10.0
    >>> best.record(torch.tensor([4.0, 6.0]))   # member 0 improved, member 1 did not
    >>> weight.data += 10.0
    >>> best.restore()
    >>> weight.detach().flatten().tolist()
    [11.0, 2.0]
    """

    def __init__(
        self, parameters: list[nn.Parameter], optimizer: torch.optim.Optimizer, ensemble_size: int | None
    ) -> None:
        self.members = ensemble_size or 1
        self.ensemble = ensemble_size is not None
        if self.ensemble:
            for p in parameters:
                if p.dim() == 0 or p.shape[0] != self.members:
                    raise ValueError(
                        f"every parameter needs the member axis first ({self.members} members), "
                        f"got shape {tuple(p.shape)}"
                    )
        self.parameters = parameters
        self.optimizer = optimizer
        self.lowest = torch.full((self.members,), float("inf"), dtype=torch.float64)
        self.steps = torch.full((self.members,), -1, dtype=torch.long)
        self.count = 0
        self.saved = [self._tensors(p) for p in parameters]

    def _tensors(self, parameter: nn.Parameter) -> dict[str, torch.Tensor]:
        """The parameter and its optimiser moments (zeros before the optimiser's first step,
        which is what Adam starts from)."""
        state = self.optimizer.state.get(parameter, {})
        tensors = {"parameter": parameter.detach().clone()}
        for name, value in state.items():
            if torch.is_tensor(value) and value.shape == parameter.shape:
                tensors[name] = value.detach().clone()
        return tensors

    def _mask(self, improved: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        if not self.ensemble:
            return improved.reshape(()).to(like.device)
        return improved.reshape(-1, *([1] * (like.dim() - 1))).to(like.device)

    def record(self, losses: torch.Tensor) -> None:
        """Keep the current parameters of every member whose loss (shape ``(E,)``) is its lowest
        so far; call it after the loss is computed and before the optimiser steps."""
        if losses.shape != (self.members,):
            raise ValueError(f"losses: expected shape ({self.members},), got {tuple(losses.shape)}")
        improved = losses.detach().cpu().double() < self.lowest
        self.lowest = torch.where(improved, losses.detach().cpu().double(), self.lowest)
        self.steps = torch.where(improved, torch.tensor(self.count), self.steps)
        self.count += 1
        for p, saved in zip(self.parameters, self.saved, strict=True):
            current = self._tensors(p)
            for name, value in current.items():
                kept = saved.get(name, torch.zeros_like(value))
                saved[name] = torch.where(self._mask(improved, value), value, kept)

    def restore(self) -> None:
        """Write each member's kept parameters and moments back (moments that did not exist at
        its best step are set to zero)."""
        with torch.no_grad():
            for p, saved in zip(self.parameters, self.saved, strict=True):
                p.copy_(saved["parameter"])
                state = self.optimizer.state.get(p, {})
                for name, value in state.items():
                    if torch.is_tensor(value) and value.shape == p.shape:
                        value.copy_(saved.get(name, torch.zeros_like(value)))
