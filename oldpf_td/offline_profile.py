"""The pieces of a pre-training that converges: schedule, adaptive clipping, a blow-up guard.

Supervised pre-training of a tracking filter is chaotic: on some seeds (and some CPUs) the
loss falls for a few steps, then climbs to hundreds of times its lowest
(``docs/results/report.md``). :func:`~oldpf_td.offline.pretrain` with a
:class:`ConvergedOptions` uses:

- a cosine learning-rate schedule (:func:`cosine_factor`);
- gradient clipping at a multiple of the recent median gradient norm (:class:`AdaptiveClip`),
  which needs no threshold in the loss's units;
- a guard (:class:`MemberStepScale` with :class:`~oldpf_td.addons.best_members.BestMembers`): a
  member whose loss climbs above its lowest by more than ``guard_factor - 1`` times the fall
  from its first loss to its lowest, or than its step-to-step loss noise when that is larger
  (:class:`LossNoise`; a blow-up, whatever the loss's sign or units), is put
  back to the parameters
  (and optimiser moments) of that lowest loss, and its learning rate is halved; each member's
  step is scaled by itself, so the members of an ensemble stay independent;
- a held-out validation set: every ``validate_every`` steps each member's validation loss is
  measured, and the member ends at the parameters of its lowest one.

:class:`PretrainReport` records what happened and prints a summary.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import nn

__all__ = [
    "AdaptiveClip",
    "ConvergedOptions",
    "LossNoise",
    "MemberStepScale",
    "NoProgressError",
    "PretrainReport",
    "cosine_factor",
]


@dataclass(frozen=True)
class ConvergedOptions:
    """Options of the converged pre-training profile (``pretrain=converged``).

    Attributes:
        validation_fraction: share of each member's trajectories held out for validation.
        validate_every: optimiser steps between validation passes.
        min_lr_ratio: the cosine schedule's final learning rate, as a share of the first.
        clip_factor: clip each member's gradient norm at this multiple of the median of its
            recent norms (``None``: no clipping).
        clip_window: how many recent norms the median looks at.
        guard_factor: a member's loss above its lowest by more than ``guard_factor - 1``
            times its fall so far (first minus lowest) or its loss noise, whichever is larger,
            triggers the guard (``None``: no guard).
    """

    validation_fraction: float = 0.1
    validate_every: int = 25
    min_lr_ratio: float = 0.05
    clip_factor: float | None = 3.0
    clip_window: int = 20
    guard_factor: float | None = 4.0

    def __post_init__(self) -> None:
        if not 0.0 < self.validation_fraction < 1.0:
            raise ValueError(f"validation_fraction must lie in (0, 1), got {self.validation_fraction!r}")
        if self.validate_every < 1:
            raise ValueError(f"validate_every must be >= 1, got {self.validate_every!r}")
        if not 0.0 < self.min_lr_ratio <= 1.0:
            raise ValueError(f"min_lr_ratio must lie in (0, 1], got {self.min_lr_ratio!r}")
        if self.clip_factor is not None and not self.clip_factor > 0:
            raise ValueError(f"clip_factor must be positive or None, got {self.clip_factor!r}")
        if self.guard_factor is not None and not self.guard_factor > 1:
            raise ValueError(f"guard_factor must be > 1 or None, got {self.guard_factor!r}")


def cosine_factor(step: int, total: int, min_ratio: float) -> float:
    """The learning-rate factor of a cosine schedule from 1 at step 0 to ``min_ratio`` at the end.

    >>> cosine_factor(0, 10, 0.1), round(cosine_factor(10, 10, 0.1), 6)
    (1.0, 0.1)
    """
    if total <= 1:
        return 1.0
    progress = min(max(step / total, 0.0), 1.0)
    return min_ratio + (1.0 - min_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))


class AdaptiveClip:
    """Each member's gradient norm clipped at ``factor`` times the median of its recent norms.

    The first norm is never clipped (no history). Scale-free: it needs no threshold in the
    loss's units, which differ by orders of magnitude between tasks.

    >>> clip = AdaptiveClip(2.0, window=5, members=1)
    >>> [round(clip.limits(torch.tensor([n])).item(), 1) for n in (1.0, 1.0, 10.0)]
    [inf, 2.0, 2.0]
    """

    def __init__(self, factor: float, window: int, members: int) -> None:
        self.factor, self.window = float(factor), int(window)
        self.history = torch.empty(0, members, dtype=torch.float64)

    def limits(self, norms: torch.Tensor) -> torch.Tensor:
        """Each member's limit for this step ``(E,)``; then ``norms`` (unclipped) join the history."""
        norms = norms.detach().cpu().double().reshape(1, -1)
        if self.history.shape[0] == 0:
            limit = torch.full((norms.shape[1],), math.inf, dtype=torch.float64)
        else:
            limit = self.factor * self.history[-self.window :].median(0).values
        self.history = torch.cat([self.history, norms])[-self.window :]
        return limit


class LossNoise:
    """Each member's step-to-step loss noise: the median absolute change over its recent steps.

    The guard's tolerance is at least this floor, so that a member whose loss has barely
    fallen yet (its first steps, a plateau) is not restored for the noise of its minibatch
    losses: without it, a member's fall is 0 at its first step, any rise is a "blow-up", and
    each restore halves its step until it no longer learns. The floor is infinite until two
    changes are recorded (no guard before there is a noise to compare with).

    >>> noise = LossNoise(window=4, members=2)
    >>> for losses in ([5.0, 5.0], [4.0, 5.5], [4.5, 5.0]):
    ...     noise.record(torch.tensor(losses, dtype=torch.float64))
    >>> noise.floor().tolist()
    [0.5, 0.5]
    """

    def __init__(self, window: int, members: int) -> None:
        self.window = int(window)
        self.history = torch.empty(0, members, dtype=torch.float64)

    def record(self, losses: torch.Tensor) -> None:
        """Add this step's losses ``(E,)`` (non-finite ones are kept out of the floor)."""
        self.history = torch.cat([self.history, losses.detach().cpu().double().reshape(1, -1)])
        self.history = self.history[-(self.window + 1) :]

    def floor(self) -> torch.Tensor:
        """Each member's median absolute loss change ``(E,)``; ``inf`` before two changes."""
        changes = self.history.diff(dim=0).abs()
        if changes.shape[0] < 2:
            return torch.full((self.history.shape[1],), math.inf, dtype=torch.float64)
        changes = torch.where(torch.isfinite(changes), changes, torch.nan)
        return changes.nanmedian(0).values


class MemberStepScale:
    """Scale each ensemble member's optimiser step by its own factor.

    For Adam(W) an update is linear in the learning rate, so ``p <- p0 + s (p1 - p0)`` around
    a step ``p0 -> p1`` is the step at ``s`` times the rate, member by member (``s = 0``
    skips it). The members' shared param-group rate is left alone.

    >>> w = nn.Parameter(torch.zeros(2, 1))
    >>> opt = torch.optim.SGD([w], lr=1.0)
    >>> scale = MemberStepScale([w], 2)
    >>> scale.factors[1] = 0.5
    >>> w.grad = -torch.ones(2, 1)
    >>> scale.step(opt)
    >>> w.detach().flatten().tolist()
    [1.0, 0.5]
    """

    def __init__(self, parameters: list[nn.Parameter], members: int) -> None:
        self.parameters = parameters
        self.members = members
        self.factors = torch.ones(members, dtype=torch.float64)
        self.ensemble = members > 1

    def step(self, optimizer: torch.optim.Optimizer) -> None:
        """``optimizer.step()``, each member's move scaled by its factor."""
        if bool((self.factors == 1.0).all()):
            optimizer.step()
            return
        before = [p.detach().clone() for p in self.parameters]
        optimizer.step()
        with torch.no_grad():
            if not self.ensemble and len({(p.dtype, p.device) for p in self.parameters}) == 1:
                # One factor for all: the same arithmetic in three multi-tensor calls.
                p = self.parameters[0]
                moves = torch._foreach_sub(self.parameters, before)
                torch._foreach_mul_(moves, self.factors.to(p.dtype).to(p.device).reshape(()))
                torch._foreach_copy_(self.parameters, torch._foreach_add(before, moves))
                return
            for p, p0 in zip(self.parameters, before, strict=True):
                shape = (-1, *([1] * (p.dim() - 1))) if self.ensemble else ()
                s = self.factors.to(p.dtype).to(p.device).reshape(shape)
                p.copy_(p0 + s * (p - p0))


class NoProgressError(RuntimeError):
    """A member's validation loss never fell below its first pass: its pre-training did nothing.

    Raised rather than handing on the untrained filter as if it were pre-trained.
    """


@dataclass
class PretrainReport:
    """What a pre-training did, step by step.

    Attributes:
        train: each step's training loss per member.
        validation: ``(step, per-member loss)`` of each validation pass.
        restores: ``(step, member)`` of each guard restore.
        chosen_steps: each member's step whose parameters it ended with (-1: the last).
    """

    train: list[list[float]] = field(default_factory=list)
    validation: list[tuple[int, list[float]]] = field(default_factory=list)
    restores: list[tuple[int, int]] = field(default_factory=list)
    chosen_steps: list[int] = field(default_factory=list)

    def check_progress(self) -> None:
        """Raise :class:`NoProgressError` naming each member that ended at its first
        validation pass although later passes were made (it never improved).

        >>> report = PretrainReport([], [(0, [2.0, 1.0]), (5, [1.0, 1.5])], [], [5, 0])
        >>> try:
        ...     report.check_progress()
        ... except NoProgressError as error:
        ...     print(str(error)[:58])
        pre-training never improved member(s) [1] on their validat
        """
        if len(self.validation) < 2:
            return
        first_step = self.validation[0][0]
        stuck = [m for m, step in enumerate(self.chosen_steps) if step == first_step]
        if not stuck:
            return
        first = [self.validation[0][1][m] for m in stuck]
        later = [min(losses[m] for _, losses in self.validation[1:]) for m in stuck]
        raise NoProgressError(
            f"pre-training never improved member(s) {stuck} on their validation loss in "
            f"{self.validation[-1][0]} steps (first pass {', '.join(f'{v:.4g}' for v in first)}, "
            f"lowest later pass {', '.join(f'{v:.4g}' for v in later)}): they would be their "
            "untrained filters; lower the learning rate or check their data"
        )

    def summary(self) -> str:
        """One printed paragraph: losses first, lowest, last; validation; restores.

        >>> lines = PretrainReport([[4.0], [2.0], [3.0]], [(1, [3.0])], [], [1]).summary().splitlines()
        >>> print(lines[0].split(", ")[-1])
        last 3.000e+00 (lowest + 1.00e+00: 50.0% of the fall)
        >>> print(lines[1])
        validation loss: lowest 3.000e+00 (pass at step 1); ended at each member's best: steps [1]
        """
        if not self.train:
            return "pre-training: no steps"
        totals = [sum(values) for values in self.train]
        lowest = min(totals)
        # The likelihood loss is in nats and may be near zero or negative: the rise from the
        # lowest is shown as a difference, and against the fall from the first loss.
        fall, rise = totals[0] - lowest, totals[-1] - lowest
        share = f"{rise / fall:.1%} of the fall" if fall > 0 else "no fall"
        lines = [
            f"pre-training ({len(totals)} steps): training loss first {totals[0]:.3e}, "
            f"lowest {lowest:.3e}, last {totals[-1]:.3e} (lowest + {rise:.2e}: {share})"
        ]
        if self.validation:
            best = min(self.validation, key=lambda item: sum(item[1]))
            lines.append(
                f"validation loss: lowest {sum(best[1]):.3e} (pass at step {best[0]}); "
                f"ended at each member's best: steps {self.chosen_steps}"
            )
        lines.append(f"guard restores: {len(self.restores)}" if self.restores else "guard restores: none")
        return "\n".join(lines)
