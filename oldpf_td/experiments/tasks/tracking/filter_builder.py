"""The tracking task's filters: the NF-DPF of ``filter.dynamics`` with the tracking networks,
or the bootstrap filter of the true models (the turn learned)."""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from oldpf_td.experiments.filters_from_config import check_dynamics, proposal_kind
from oldpf_td.experiments.task_types import ExperimentData
from oldpf_td.experiments.tasks.tracking.models import (
    BearingEncoder,
    KinematicMean,
    SensorInversionProposal,
    TrackingDynamics,
    TrackingMeasurement,
    tracking_birth,
    tracking_state_normaliser,
)
from oldpf_td.modules.dynamics import FlowDynamics, TranslationInvariantDynamics
from oldpf_td.modules.filter import ParticleFilter, build_filter
from oldpf_td.modules.linearised import LinearisedGaussianProposal
from oldpf_td.modules.maps import FixedAffine
from oldpf_td.modules.nfdpf import flow_dynamics, nf_dpf
from oldpf_td.modules.noise import DiagonalGaussianNoise
from oldpf_td.modules.resampling import Resampler

__all__ = ["TRACKING_DYNAMICS", "TURN_STATE_NOISE", "tracking_task_filter"]


def tracking_task_filter(
    data: ExperimentData, filter_cfg: Any, num_particles: int, common: dict[str, Any]
) -> ParticleFilter:
    """The ``tracking`` task's :attr:`~oldpf_td.experiments.task_types.Task.filter_builder`: the NF-DPF
    of ``filter.dynamics`` (:data:`TRACKING_DYNAMICS`), or with ``known`` the bootstrap filter
    of the true models (the turn learned)."""
    if filter_cfg.dynamics == "known":
        return _known_tracking_filter(data, filter_cfg, num_particles, common["resampler"])
    check_dynamics(filter_cfg, TRACKING_DYNAMICS, "tracking")
    return _tracking_filter(data, filter_cfg, common)


#: ``filter.dynamics`` on tracking: the generic flow, the same translation-invariant, the
#: grey-box kinematic mean, the kinematics with the turn rate carried and only the noise learned,
#: the true form.
TRACKING_DYNAMICS = ("flow", "invariant", "kinematic", "turn_state", "known")


def _tracking_filter(data: ExperimentData, filter_cfg: Any, common: dict[str, Any]) -> ParticleFilter:
    """The tracking NF-DPF: generic networks, the measurement's physical form with
    ``filter.measurement=known``, and a defensive share with ``filter.defensive_fraction``
    (:func:`~oldpf_td.modules.defensive.defend`)."""
    states = data.pretrain.get("state")
    dx, dy = states.shape[-1], data.pretrain.get("observation").shape[-1]
    measurement = None
    if filter_cfg.measurement == "known":
        params = data.params["pretrain"]
        measurement = TrackingMeasurement(params, True, True, ensemble_size=data.ensemble_size)
    encoder = BearingEncoder()
    state_normaliser = (
        tracking_state_normaliser()
        if filter_cfg.state_scaling == "fixed"
        else tracking_state_normaliser(states)
    )
    networks = dict(
        state_normaliser=state_normaliser,
        obs_normaliser=FixedAffine(torch.tensor([-60.0, 0.0]), torch.tensor([10.0, 1.0])),
        obs_encoder=encoder,
        obs_features=encoder.out_features,
        measurement=measurement,
    )
    if filter_cfg.dynamics == "kinematic":
        networks["dynamics"] = _kinematic_dynamics(data, state_normaliser, common)
    if filter_cfg.dynamics == "turn_state":
        networks["dynamics"] = _turn_state_dynamics(data, common)
    if proposal_kind(filter_cfg) == "linearised":
        networks["proposal"] = _linearised_proposal(networks, measurement, filter_cfg)
    if filter_cfg.dynamics == "invariant":
        generic = _generic_dynamics(data, state_normaliser, common)
        networks["dynamics"] = TranslationInvariantDynamics(generic, position_dims=2)
    fraction = filter_cfg.defensive_fraction
    if fraction:
        params = data.params["pretrain"]
        networks["defensive"] = (
            tracking_birth(params) if measurement is None else SensorInversionProposal(measurement)
        )
        networks.update(
            birth=tracking_birth(params), defensive_fraction=float(fraction), jump=float(filter_cfg.jump)
        )
    return nf_dpf(dx, dy, data.prior, **networks, **common)


def _generic_dynamics(
    data: ExperimentData, state_normaliser: FixedAffine, common: dict[str, Any]
) -> FlowDynamics:
    """The generic flow dynamics that :func:`~oldpf_td.modules.nfdpf.nf_dpf` would build."""
    return flow_dynamics(
        data.pretrain.get("state").shape[-1],
        common["hidden"],
        common["num_blocks"],
        common["dynamics_scale"],
        state_normaliser,
        common["ensemble_size"],
        common["dynamics_linear_weight"],
    )


def _kinematic_dynamics(data: ExperimentData, state_normaliser: FixedAffine, common: dict[str, Any]):
    """``filter.dynamics=kinematic``: the generic flow dynamics around a grey-box mean, the
    coordinated-turn kinematics plus the learned correction (:class:`KinematicMean`)."""
    dynamics = _generic_dynamics(data, state_normaliser, common)
    dynamics.mean_map = KinematicMean(dynamics.mean_map, data.params["pretrain"].sampling_period)
    return dynamics


#: The turn-rate-carrying dynamics' starting noise, which pre-training fits (position m, velocity m/s,
#: turn rate rad/s, a step).
TURN_STATE_NOISE = (1.0, 0.1, 1e-4)


def _turn_state_dynamics(data: ExperimentData, common: dict[str, Any]) -> FlowDynamics:
    """``filter.dynamics=turn_state``: the coordinated-turn kinematics with the turn rate carried
    as part of the state (:class:`KinematicMean` around the identity: no network) and a learned
    diagonal Gaussian noise, one scale per coordinate (unbounded log-scales). The shift of the
    turn is then a change of the state, not of a parameter: what learns is the noise."""
    position, velocity, turn = TURN_STATE_NOISE
    noise = DiagonalGaussianNoise(
        5,
        torch.tensor([position, position, velocity, velocity, turn]),
        ensemble_size=common["ensemble_size"],
        parameterisation="log",
    )
    return FlowDynamics(5, KinematicMean(nn.Identity(), data.params["pretrain"].sampling_period), noise)


def _linearised_proposal(networks: dict[str, Any], measurement: nn.Module | None, filter_cfg: Any):
    """``filter.proposal=linearised``: one extended-Kalman update a particle
    (:class:`~oldpf_td.modules.linearised.LinearisedGaussianProposal`); it needs the sensor's
    form and a Gaussian transition."""
    if measurement is None or filter_cfg.dynamics != "turn_state":
        raise ValueError(
            "filter.proposal=linearised needs filter.measurement=known and filter.dynamics=turn_state "
            f"(a Gaussian transition), got measurement={filter_cfg.measurement!r}, "
            f"dynamics={filter_cfg.dynamics!r}"
        )
    return LinearisedGaussianProposal(networks["dynamics"], measurement)


def _known_tracking_filter(
    data: ExperimentData, filter_cfg: Any, num_particles: int, resampler: Resampler
) -> ParticleFilter:
    """``filter.dynamics=known``: a bootstrap filter with the true tracking models, only the turn
    constant learned (from the pre-training value). The measurement's constants stay fixed: the
    shift is in the dynamics, and learning them from a lost filter's gradient moves them off."""
    if filter_cfg.measurement != "known":
        raise ValueError(
            "filter.dynamics=known needs filter.measurement=known (a bootstrap filter, no networks)"
        )
    params = data.params["pretrain"]
    inflation = float(filter_cfg.noise_inflation)
    return build_filter(
        dynamics=TrackingDynamics(params, inflation, learn_turn=True, ensemble_size=data.ensemble_size),
        measurement=TrackingMeasurement(params),
        prior=data.prior,
        num_particles=num_particles,
        resampler=resampler,
    )
