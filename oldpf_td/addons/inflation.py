"""Widen a learned transition that is too sharp for the filter's particles, by the evidence.

Fitting the dynamics by likelihood learns the data's own noise; on a nearly deterministic
task (the maneuvering target) a bootstrap filter of 100 particles that proposes from it cannot
correct its own errors. :func:`calibrate_inflation` filters held-out trajectories with the
dynamics' noise scales multiplied by each candidate factor (the density and the draws both,
:meth:`~oldpf_td.modules.noise.DiagonalGaussianNoise.set_inflation`), under common random
numbers, and keeps for each ensemble member the factor with the highest mean log-evidence.
What was learned is unchanged: only the filter's width is chosen, by the filter's own
evidence estimate at its own number of particles, with no labels
(``docs/results/report.md``: on the tracking task the evidence peaks where the error is
lowest when the model is right).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn

from oldpf_td.modules.noise import DiagonalGaussianNoise

if TYPE_CHECKING:
    from oldpf_td.online import OnlineLearner

__all__ = ["InflationChoice", "WidthSearch", "calibrate_inflation", "dynamics_noises"]


@dataclass(frozen=True)
class InflationChoice:
    """What :func:`calibrate_inflation` measured and chose.

    Attributes:
        factors: the candidate factors ``(K,)``.
        evidence: each factor's mean log-evidence a trajectory, per member ``(K, E)``.
        chosen: each member's factor ``(E,)``, the one of highest evidence.
    """

    factors: torch.Tensor
    evidence: torch.Tensor
    chosen: torch.Tensor

    def summary(self) -> str:
        """One line: the factors chosen and the evidence gained over a factor of 1.

        >>> evidence = torch.tensor([[-9.0], [-5.0]])
        >>> choice = InflationChoice(torch.tensor([1.0, 4.0]), evidence, torch.tensor([4.0]))
        >>> choice.summary()
        'dynamics noise inflation by held-out evidence: factors [4.0], +4.0 nats a trajectory over 1'
        """
        best = self.evidence.max(0).values
        ones = (self.factors == 1.0).nonzero().flatten()
        if len(ones) == 0:
            gain = ""
        else:
            gain = f", +{(best - self.evidence[ones[0]]).mean().item():.1f} nats a trajectory over 1"
        return f"dynamics noise inflation by held-out evidence: factors {self.chosen.tolist()}{gain}"


def dynamics_noises(particle_filter: nn.Module) -> list[DiagonalGaussianNoise]:
    """The diagonal Gaussian noise modules of the filter's dynamics (their names hold ``dynamics``)."""
    return [
        m
        for name, m in particle_filter.named_modules()
        if isinstance(m, DiagonalGaussianNoise) and "dynamics" in name
    ]


def _set(noises: Sequence[DiagonalGaussianNoise], factor: torch.Tensor) -> None:
    for noise in noises:
        noise.set_inflation(factor)


def _member_evidence(
    particle_filter: nn.Module,
    trajectories: TensorDictBase,
    members: int,
    seed: int,
    particles: TensorDictBase | None = None,
) -> torch.Tensor:
    """Each member's mean log-evidence a trajectory ``(E,)`` (member-contiguous rows), filtered
    from ``particles`` (``None``: the prior's)."""
    with torch.no_grad():
        generator = torch.Generator().manual_seed(seed)
        outputs, _ = particle_filter.filter(trajectories, particles, generator=generator)
    per_trajectory = outputs.get("log_evidence").sum(-1).double()
    return per_trajectory.reshape(members, -1).mean(1).cpu()


def calibrate_inflation(
    particle_filter: nn.Module,
    trajectories: TensorDictBase,
    factors: Sequence[float],
    ensemble_size: int | None = None,
    seed: int = 0,
) -> InflationChoice:
    """Set each member's dynamics noise inflation to the candidate of highest held-out evidence.

    Args:
        particle_filter: the filter; its dynamics must hold at least one
            :class:`~oldpf_td.modules.noise.DiagonalGaussianNoise`.
        trajectories: held-out trajectories with ``observation``, batch ``[E * M, T]``
            (``M`` a member, member-contiguous); labels are not used.
        factors: candidate factors, each positive.
        ensemble_size: ``E``, or ``None`` for one filter.
        seed: the common random numbers of every candidate's pass.

    Returns:
        The :class:`InflationChoice`; the filter is left at the chosen factors.

    >>> from oldpf_td.modules.linear_gaussian import known_linear_gaussian
    >>> from oldpf_td.modules.filter import build_filter
    >>> from oldpf_td.modules.nfdpf import flow_dynamics
    >>> from oldpf_td.data.lgssm import lgssm_params, simulate_lgssm
    >>> params = lgssm_params(2, "online", "code")
    >>> data = simulate_lgssm(params, 8, 20, generator=torch.Generator().manual_seed(0))
    >>> _, measurement, prior = known_linear_gaussian(params)
    >>> pf = build_filter(dynamics=flow_dynamics(2, scale=0.01), measurement=measurement, prior=prior,
    ...                   num_particles=64)
    >>> choice = calibrate_inflation(pf, data, [1.0, 10.0, 100.0])
    >>> choice.chosen.tolist()   # 0.01 is far too sharp for the data's noise
    [100.0]
    """
    candidates = torch.as_tensor([float(f) for f in factors], dtype=torch.float64)
    if candidates.numel() == 0 or not bool((candidates > 0).all()):
        raise ValueError(f"factors: expected positive numbers, got {list(factors)}")
    noises = dynamics_noises(particle_filter)
    if not noises:
        raise ValueError(
            f"{type(particle_filter).__name__} has no DiagonalGaussianNoise in its dynamics to inflate"
        )
    members = ensemble_size or 1
    if trajectories.batch_size[0] % members:
        raise ValueError(
            f"trajectories: {trajectories.batch_size[0]} rows do not split into {members} members"
        )
    evidence = []
    for factor in candidates:
        _set(noises, factor)
        evidence.append(_member_evidence(particle_filter, trajectories, members, seed))
    table = torch.stack(evidence)
    chosen = candidates[table.argmax(0)]
    _set(noises, chosen if ensemble_size else chosen[0])
    return InflationChoice(candidates, table, chosen)


def _member_inflation(noises: Sequence[DiagonalGaussianNoise]) -> torch.Tensor:
    """The inflation each member filters with, ``(E,)`` (``(1,)`` for one filter)."""
    return noises[0].log_inflation.detach().reshape(-1).exp().double().cpu()


class WidthSearch:
    """Choose the width of the dynamics' noise online by the recent evidence (a learner plug-in).

    The noise a filter proposes with must be wide enough for its particles, and the width that
    pre-training's held-out trajectories prefer need not be the one the stream prefers. Every
    ``every`` windows this plug-in filters the last ``history`` windows again, from the particles
    carried at their start and under common random numbers, with each member's inflation
    (:meth:`~oldpf_td.modules.noise.DiagonalGaussianNoise.set_inflation`) multiplied by each of
    ``steps``, and each member keeps the multiplier of highest log-evidence: a line search in
    the log of one scalar a member, by the evidence, with no labels. It uses only windows the
    filter has already run (causal), and it moves the width by at most the largest step a
    search, so it can go on as long as the stream does. The learned noise itself is left to the
    learner's optimiser; the search scales it.

    Args:
        steps: the multipliers tried (positive; ``1`` is always tried, so a search never loses
            evidence on its history).
        every: windows between searches (``>= 1``); the first comes after ``every`` windows.
        history: the past windows filtered again at each search (``>= 1``).
        seed: the common random numbers of a search are ``seed + window index``.

    Raises:
        ValueError: an argument out of range, naming it; at :meth:`attach`, a filter whose
            dynamics have no :class:`~oldpf_td.modules.noise.DiagonalGaussianNoise`.

    >>> search = WidthSearch(steps=(0.5, 2.0), every=20, history=10)
    >>> search.steps, search.setup()["width_search"]["every"]
    ((0.5, 1.0, 2.0), 20)
    """

    def __init__(
        self, steps: Sequence[float] = (0.5, 1.0, 2.0), every: int = 50, history: int = 25, seed: int = 0
    ) -> None:
        values = sorted({float(v) for v in (*steps, 1.0)})
        if not all(v > 0 and v < float("inf") for v in values):
            raise ValueError(f"steps: expected positive multipliers, got {list(steps)}")
        for name, value in (("every", every), ("history", history)):
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"{name}: expected an integer >= 1, got {value!r}")
        self.steps, self.every, self.history, self.seed = tuple(values), every, history, seed
        self._past: deque[tuple[TensorDictBase | None, torch.Tensor]] = deque(maxlen=history)
        self._noises: list[DiagonalGaussianNoise] = []
        self._members = 1

    def setup(self) -> dict[str, Any]:
        """The options, in the checkpoint's set-up."""
        options = {"steps": list(self.steps), "every": self.every, "history": self.history, "seed": self.seed}
        return {"width_search": options}

    def attach(self, learner: OnlineLearner) -> None:
        """Find the filter's dynamics noises."""
        self._noises = dynamics_noises(learner.particle_filter)
        if not self._noises:
            name = type(learner.particle_filter).__name__
            raise ValueError(f"WidthSearch: {name} has no DiagonalGaussianNoise in its dynamics to widen")
        self._members = learner.ensemble_size or 1

    def before_window(
        self, learner: OnlineLearner, window: TensorDictBase, particles: TensorDictBase | None, index: int
    ) -> None:
        """Search on the past windows when due, then remember this one (its start and readings)."""
        if index > 0 and index % self.every == 0 and self._past:
            self._search(learner, index)
        key = learner.particle_filter.observation_key
        start = None if particles is None else particles.detach().clone()
        self._past.append((start, window.get(key).detach().clone()))

    def _search(self, learner: OnlineLearner, index: int) -> None:
        start, _ = self._past[0]
        key = learner.particle_filter.observation_key
        readings = torch.cat([observation for _, observation in self._past], dim=1)
        history = TensorDict({key: readings}, batch_size=readings.shape[:2])
        current = _member_inflation(self._noises)  # (E,), or (1,) where the members share it
        evidence, pf = [], learner.particle_filter
        for step in self.steps:
            _set(self._noises, current * step)
            member = _member_evidence(pf, history, self._members, self.seed + index, start)
            evidence.append(member if current.numel() > 1 else member.mean(0, keepdim=True))
        best = torch.as_tensor(self.steps, dtype=torch.float64)[torch.stack(evidence).argmax(0)]
        _set(self._noises, current * best)

    def metrics(self, learner: OnlineLearner, index: int) -> dict[str, float]:
        """``width``: the mean over members of the inflation the next window filters with."""
        return {"width": _member_inflation(self._noises).mean().item()}

    def state_dict(self) -> dict[str, Any]:
        """The remembered windows (a resume searches on the same history)."""
        return {"past": list(self._past)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict`'s windows."""
        self._past = deque(state["past"], maxlen=self.history)

