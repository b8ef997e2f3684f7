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

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from torch import nn

from oldpf_td.modules.noise import DiagonalGaussianNoise

__all__ = ["InflationChoice", "calibrate_inflation", "dynamics_noises"]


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
    particle_filter: nn.Module, trajectories: TensorDictBase, members: int, seed: int
) -> torch.Tensor:
    """Each member's mean log-evidence a trajectory ``(E,)`` (member-contiguous rows)."""
    with torch.no_grad():
        outputs, _ = particle_filter(trajectories, generator=torch.Generator().manual_seed(seed))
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

    >>> from oldpf_td.modules.known import linear_gaussian_model
    >>> from oldpf_td.modules.filter import build_filter
    >>> from oldpf_td.modules.nfdpf import flow_dynamics
    >>> from oldpf_td.data.lgssm import lgssm_params, simulate_lgssm
    >>> params = lgssm_params(2, "online", "code")
    >>> data = simulate_lgssm(params, 8, 20, generator=torch.Generator().manual_seed(0))
    >>> _, measurement, prior = linear_gaussian_model(params)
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
