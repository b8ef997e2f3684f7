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

__all__ = ["BestMembers", "member_rows"]

_STEP = "step at best"
# Adam's moment -> the index of its decay in ``betas``.
_ADAM_BETA = {"exp_avg": 0, "exp_avg_sq": 1, "max_exp_avg_sq": 1}


def member_rows(values: torch.Tensor, like: torch.Tensor, ensemble: bool) -> torch.Tensor:
    """``values`` (one per member, ``(E,)``) shaped to broadcast over a tensor ``like`` a
    parameter (member axis first); without an ensemble the single value as a scalar.

    >>> member_rows(torch.tensor([1.0, 2.0]), torch.zeros(2, 3, 4), True).shape
    torch.Size([2, 1, 1])
    """
    if not ensemble:
        return values.reshape(()).to(like.device)
    return values.reshape(-1, *([1] * (like.dim() - 1))).to(like.device)


class BestMembers:
    """The parameters, and the optimiser's per-parameter moments, at each member's lowest loss.

    Args:
        parameters: the trained parameters. With ``ensemble_size``, each has the member axis
            first, as in a filter built with ``ensemble_size``.
        optimizer: its state tensors shaped like a parameter (Adam's moments) are kept with
            the parameter; the step count, shared by the members, is left as it ends (see
            :meth:`restore`).
        ensemble_size: the number of members ``E`` (``None``: one filter).

    Attributes:
        lowest: each member's lowest loss so far, ``(E,)``.
        best_steps: the index of the :meth:`record` call that gave it, ``(E,)`` (-1: none yet).

    >>> weight = nn.Parameter(torch.tensor([[1.0], [2.0]]))
    >>> best = BestMembers([weight], torch.optim.SGD([weight], lr=1.0), ensemble_size=2)
    >>> best.record(torch.tensor([5.0, 5.0]))   # both members' lowest so far
    >>> weight.data += 10.0
    >>> best.record(torch.tensor([4.0, 6.0]))   # member 0 improved, member 1 did not
    >>> weight.data += 10.0
    >>> best.restore()
    >>> weight.detach().flatten().tolist(), best.best_steps.tolist()
    ([11.0, 2.0], [1, 0])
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
        self.best_steps = torch.full((self.members,), -1, dtype=torch.long)
        self.count = 0
        self.saved = [self._tensors(p) for p in parameters]

    def _tensors(self, parameter: nn.Parameter, copy: bool = True) -> dict[str, torch.Tensor]:
        """The parameter, its optimiser moments (zeros before the optimiser's first step,
        which is what Adam starts from) and the optimiser's step count, per member; with
        ``copy=False`` the live tensors, detached (for ``torch.where``, which copies)."""
        state = self.optimizer.state.get(parameter, {})
        tensors = {"parameter": parameter.detach()}
        for name, value in state.items():
            if torch.is_tensor(value) and value.shape == parameter.shape:
                tensors[name] = value.detach()
        if copy:
            tensors = {name: value.clone() for name, value in tensors.items()}
        tensors[_STEP] = torch.full((self.members,), float(state.get("step", 0.0)), dtype=torch.float64)
        return tensors

    def _per_member(self, values: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        return member_rows(values, like, self.ensemble)

    def record(self, losses: torch.Tensor) -> None:
        """Keep the current parameters of every member whose loss (shape ``(E,)``) is its lowest
        so far; call it after the loss is computed and before the optimiser steps."""
        if losses.shape != (self.members,):
            raise ValueError(f"losses: expected shape ({self.members},), got {tuple(losses.shape)}")
        scores = losses.detach().cpu().double()
        improved = scores < self.lowest
        self.lowest = torch.where(improved, scores, self.lowest)
        self.best_steps = torch.where(improved, torch.tensor(self.count), self.best_steps)
        self.count += 1
        self.keep(improved)

    def keep(self, members: torch.Tensor) -> None:
        """Keep the current parameters and moments of the members in a boolean ``(E,)`` mask
        (whatever their loss), as :meth:`record` does for those that improved."""
        if not bool(members.any()):
            return
        if not self.ensemble:
            self._keep_all()
            return
        for p, saved in zip(self.parameters, self.saved, strict=True):
            for name, value in self._tensors(p, copy=False).items():
                mask = members if name == _STEP else self._per_member(members, value)
                saved[name] = torch.where(mask, value, saved.get(name, torch.zeros_like(value)))

    @property
    def kept_parameters(self) -> list[torch.Tensor]:
        """The kept parameters, in the order of ``parameters``."""
        return [saved["parameter"] for saved in self.saved]

    def state_dict(self) -> dict[str, object]:
        """What is kept, for checkpoints."""
        return {
            "saved": self.saved,
            "lowest": self.lowest,
            "best_steps": self.best_steps,
            "count": self.count,
        }

    def load_state_dict(self, state: dict[str, object]) -> None:
        """Restore :meth:`state_dict`."""
        self.saved, self.lowest = state["saved"], state["lowest"]
        self.best_steps, self.count = state["best_steps"], int(state["count"])

    def _keep_all(self) -> None:
        """One filter that improved: copy every tensor into its kept one (what ``torch.where``
        with a true mask gives), in one multi-tensor call."""
        targets, sources = [], []
        for p, saved in zip(self.parameters, self.saved, strict=True):
            for name, value in self._tensors(p, copy=False).items():
                kept = saved.get(name)
                if name == _STEP:
                    saved[name] = value  # a fresh tensor
                elif kept is None or kept.shape != value.shape or kept.dtype != value.dtype:
                    saved[name] = value.clone()
                else:
                    targets.append(kept)
                    sources.append(value)
        if targets:
            torch._foreach_copy_(targets, sources)

    def restore(self, members: torch.Tensor | None = None) -> None:
        """Write each member's kept parameters and moments back (moments that did not exist at
        its best step are set to zero); ``members`` (a boolean ``(E,)`` mask) restores only those.

        The step count is shared by the members, so it keeps its last value ``T``; Adam's
        moments kept at step ``t`` are rescaled by ``(1 - beta^T) / (1 - beta^t)``, so that
        their bias-corrected values, which Adam's update uses, are those of step ``t``.
        """
        chosen = torch.ones(self.members, dtype=torch.bool) if members is None else members.cpu()
        with torch.no_grad():
            for p, saved in zip(self.parameters, self.saved, strict=True):
                mask = self._per_member(chosen, p)
                p.copy_(torch.where(mask, saved["parameter"], p))
                state = self.optimizer.state.get(p, {})
                for name, value in state.items():
                    if torch.is_tensor(value) and value.shape == p.shape:
                        kept = saved.get(name, torch.zeros_like(value))
                        kept = kept * self._bias_rescale(p, name, saved[_STEP], value)
                        value.copy_(torch.where(mask, kept, value))

    def _bias_rescale(
        self, parameter: nn.Parameter, name: str, kept_steps: torch.Tensor, like: torch.Tensor
    ) -> torch.Tensor | float:
        """``(1 - beta^T) / (1 - beta^t)`` per member for Adam's moments (1 for other state)."""
        group = next(g for g in self.optimizer.param_groups if any(q is parameter for q in g["params"]))
        state = self.optimizer.state[parameter]
        if "betas" not in group or "step" not in state or name not in _ADAM_BETA:
            return 1.0
        beta = float(group["betas"][_ADAM_BETA[name]])
        last = float(state["step"])
        ratio = torch.where(kept_steps > 0, (1 - beta**last) / (1 - beta**kept_steps), 1.0)
        return self._per_member(ratio.to(like.dtype), like)
