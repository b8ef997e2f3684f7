"""The linear Gaussian task's filters: the generic NF-DPF, or the linear Gaussian form with
``A`` and ``C`` learned."""

from __future__ import annotations

from typing import Any

from oldpf_td.data.lgssm import lgssm_params
from oldpf_td.experiments.filters_from_config import check_dynamics, proposal_kind, standardiser
from oldpf_td.experiments.task_types import ExperimentData
from oldpf_td.modules.filter import ParticleFilter, build_filter
from oldpf_td.modules.learned_linear_gaussian import LinearGaussianProposal, learned_linear_gaussian
from oldpf_td.modules.nfdpf import nf_dpf
from oldpf_td.modules.resampling import Resampler

__all__ = ["lgssm_task_filter"]


def lgssm_task_filter(
    data: ExperimentData, filter_cfg: Any, num_particles: int, common: dict[str, Any]
) -> ParticleFilter:
    """The ``lgssm`` task's :attr:`~oldpf_td.experiments.task_types.Task.filter_builder`: the generic
    NF-DPF, or with ``filter.dynamics=known`` and ``filter.measurement=known`` the linear
    Gaussian form (``A`` and ``C`` learned)."""
    if "known" in (filter_cfg.dynamics, filter_cfg.measurement):
        return _known_lgssm_filter(data, filter_cfg, num_particles, common["resampler"])
    check_dynamics(filter_cfg, ("flow", "known"), "lgssm")
    if proposal_kind(filter_cfg) == "linearised":
        raise ValueError("filter.proposal=linearised is for the tracking task (filter.dynamics=turn_state)")
    states, observations = data.pretrain.get("state"), data.pretrain.get("observation")
    return nf_dpf(
        states.shape[-1],
        observations.shape[-1],
        data.prior,
        state_normaliser=standardiser(states),
        obs_normaliser=standardiser(observations),
        **common,
    )


def _known_lgssm_filter(
    data: ExperimentData, filter_cfg: Any, num_particles: int, resampler: Resampler
) -> ParticleFilter:
    """``filter.dynamics=known`` and ``filter.measurement=known`` on the LGSSM: the linear
    Gaussian form with ``A`` and ``C`` learned from the pre-training model's values, the
    noise scales fixed at theirs, and the locally optimal proposal (no networks; the dynamics
    with ``filter.proposal=bootstrap``)."""
    if filter_cfg.dynamics != "known" or filter_cfg.measurement != "known":
        raise ValueError(
            "lgssm: filter.dynamics=known and filter.measurement=known go together (the linear "
            f"Gaussian form), got dynamics={filter_cfg.dynamics!r}, "
            f"measurement={filter_cfg.measurement!r}"
        )
    d = data.stream.get("state").shape[-1]
    dynamics, measurement = learned_linear_gaussian(
        lgssm_params(d, "pretrain", data.variant),
        ensemble_size=data.ensemble_size,
        noise_parameterisation="bounded",  # the setting the lgssm tables were made with
    )
    bootstrap = proposal_kind(filter_cfg) == "bootstrap"
    return build_filter(
        dynamics=dynamics,
        measurement=measurement,
        proposal=None if bootstrap else LinearGaussianProposal(dynamics, measurement),
        prior=data.prior,
        num_particles=num_particles,
        resampler=resampler,
    )
