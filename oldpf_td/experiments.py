"""The paper's two experiments end to end: data, filters, pre-training, the
three online methods, and their summary. The examples and the benchmarks call
:func:`run_experiment` with a hydra config (see ``configs/``).
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import math
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from torch import nn

from oldpf_td.checkpoints import (
    SetupMismatchError,
    module_structure,
    read_checkpoint,
    setup_differences,
    write_checkpoint,
)
from oldpf_td.data.labels import LABEL_KEY, label_mask, with_labels
from oldpf_td.data.lgssm import lgssm_params, simulate_lgssm
from oldpf_td.data.normalisation import RunningObservationNorm
from oldpf_td.data.tracking import simulate_tracking, tracking_params
from oldpf_td.modules.filter import ParticleFilter, build_filter
from oldpf_td.modules.linear_gaussian import LinearGaussianProposal, linear_gaussian_models
from oldpf_td.modules.maps import FixedAffine
from oldpf_td.modules.nfdpf import nf_dpf
from oldpf_td.modules.priors import UniformBoxPrior
from oldpf_td.modules.resampling import Resampler, independent_schemes
from oldpf_td.modules.tracking_models import (
    BearingEncoder,
    SensorInversionProposal,
    TrackingDynamics,
    TrackingMeasurement,
    tracking_birth,
    tracking_prior,
    tracking_state_normaliser,
)
from oldpf_td.multistart import replicate_streams, widen_to_starts
from oldpf_td.online import OnlineLearner
from oldpf_td.optim import NonFiniteError, make_optimizer
from oldpf_td.pretrain_guard import ConvergedOptions, PretrainReport
from oldpf_td.replay import PretrainReplay
from oldpf_td.selection import followed_windows, select_by_evidence, window_scores_from_errors
from oldpf_td.training import METHODS, pretrain

__all__ = [
    "EXPERIMENT_METHODS",
    "LINEAR_INITS",
    "PRETRAINED_FILE",
    "PRETRAIN_CONFIG_KEYS",
    "PRETRAIN_STAGES",
    "PROPOSALS",
    "STARTS_METHODS",
    "ExperimentData",
    "Pretrained",
    "check_obs_norm_supported",
    "dynamics_linear_weight",
    "elbo_options",
    "experiment_data",
    "learned_components",
    "make_data",
    "make_filter",
    "observation_norm",
    "pretrain_config",
    "pretrain_replay",
    "pretrained_filter",
    "proposal_kind",
    "resampling_gradient",
    "run_experiment",
    "saved_pretraining",
    "set_online_hyperparameters",
    "summarise",
]


@dataclass
class ExperimentData:
    """Pre-training trajectories and the online stream of one seed."""

    name: str
    variant: str
    pretrain: TensorDictBase
    stream: TensorDictBase
    prior: nn.Module
    num_seeds: int = 1

    @property
    def ensemble_size(self) -> int | None:
        """``E`` for several seeds (one filter each, in one pass), ``None`` for one."""
        return self.num_seeds if self.num_seeds > 1 else None


#: ``ol_dpf`` and the oracle from several starts of the turn constant (see :func:`run_experiment`).
STARTS_METHODS = ("ol_dpf_starts", "oracle_starts")
#: The learner's methods and :data:`STARTS_METHODS`.
EXPERIMENT_METHODS = (*METHODS, *STARTS_METHODS)


#: Which model simulates the pre-training trajectories: ``pretrain`` (the protocol) or
#: ``online`` (the online model itself: a control without distribution shift).
PRETRAIN_STAGES = ("pretrain", "online")


def _simulate(
    experiment: Any, seed: int, steps: int, trajectories: int, length: int, pretrain_stage: str = "pretrain"
):
    generator = torch.Generator().manual_seed(seed)
    if experiment.name == "tracking":
        pre, online = (
            tracking_params(pretrain_stage, experiment.variant),
            tracking_params("online", experiment.variant),
        )
        return (
            simulate_tracking(pre, trajectories, length, generator=generator),
            simulate_tracking(online, 1, steps, generator=generator),
        )
    if experiment.name == "lgssm":
        pre = lgssm_params(experiment.d, pretrain_stage, experiment.variant)
        online = lgssm_params(experiment.d, "online", experiment.variant)
        return (
            simulate_lgssm(pre, trajectories, length, generator=generator),
            simulate_lgssm(online, 1, steps, generator=generator),
        )
    raise ValueError(f"unknown experiment {experiment.name!r}; known: ['tracking', 'lgssm']")


def make_data(
    experiment: Any,
    seeds: int | Sequence[int],
    steps: int,
    trajectories: int,
    length: int,
    pretrain_stage: str = "pretrain",
) -> ExperimentData:
    """Simulate each seed's pre-training set and online stream (``tracking`` or ``lgssm``).

    ``pretrain_stage="online"`` simulates the pre-training trajectories from the online
    model instead of the pre-training one (:data:`PRETRAIN_STAGES`): a control without
    distribution shift. The online stream is the same either way (the simulators draw
    the same random numbers whatever the parameters).

    With several seeds the data are stacked member by member: pre-training
    ``[E * M, T0]`` (member ``k`` owns rows ``k*M .. (k+1)*M - 1``) and streams
    ``[E, T]``, ready for an ensemble of ``E`` filters in one pass. The initial
    particle box is spanned by all the seeds' pre-training states.

    >>> from types import SimpleNamespace
    >>> data = make_data(SimpleNamespace(name="lgssm", d=2, variant="code"), [0, 1], 30, 4, 5)
    >>> data.pretrain.batch_size, data.stream.batch_size
    (torch.Size([8, 5]), torch.Size([2, 30]))
    """
    if pretrain_stage not in PRETRAIN_STAGES:
        raise ValueError(
            f"pretrain_stage (pretrain.stage) must be one of {list(PRETRAIN_STAGES)}, got {pretrain_stage!r}"
        )
    seeds = [seeds] if isinstance(seeds, int) else list(seeds)
    pairs = [_simulate(experiment, seed, steps, trajectories, length, pretrain_stage) for seed in seeds]
    train = torch.cat([pair[0] for pair in pairs], 0)
    stream = torch.cat([pair[1] for pair in pairs], 0)
    states = train.get("state")
    prior = tracking_prior(states) if experiment.name == "tracking" else UniformBoxPrior.from_states(states)
    return ExperimentData(experiment.name, experiment.variant, train, stream, prior, len(seeds))


def experiment_data(cfg: Any, seeds: int | Sequence[int]) -> ExperimentData:
    """:func:`make_data` for a run config: its experiment, steps and ``pretrain`` section
    (``pretrain.stage``: which model simulates the pre-training set, default ``pretrain``)."""
    pretrain = cfg.pretrain
    stage = getattr(pretrain, "stage", None) or "pretrain"
    return make_data(cfg.experiment, seeds, cfg.steps, pretrain.trajectories, pretrain.length, stage)


def _increment_scale(states: torch.Tensor, floor: float = 1e-3) -> torch.Tensor:
    """Per-dimension std of one-step state increments: the initial base scales (floored)."""
    increments = (states[:, 1:] - states[:, :-1]).reshape(-1, states.shape[-1])
    return increments.std(0).clamp_min(floor)


def _standardiser(values: torch.Tensor) -> FixedAffine:
    flat = values.reshape(-1, values.shape[-1])
    return FixedAffine(flat.mean(0), flat.std(0).clamp_min(1e-6))


def resampling_gradient(filter_cfg: Any) -> str:
    """The filter config's ``resampling_gradient`` (``values`` when absent); ``score``
    needs a resampler with independent ancestor draws."""
    gradient = getattr(filter_cfg, "resampling_gradient", None) or "values"
    if gradient == "score" and filter_cfg.resampler not in independent_schemes():
        raise ValueError(
            f"filter.resampling_gradient=score needs filter.resampler in {independent_schemes()} "
            f"(independent ancestor draws), got {filter_cfg.resampler!r}"
        )
    return gradient


def elbo_options(filter_cfg: Any) -> dict[str, Any]:
    """The :class:`~oldpf_td.objectives.OnlineELBOLoss` options of a filter config.

    >>> from types import SimpleNamespace
    >>> cfg = SimpleNamespace(resampler="multinomial", resampling_gradient="score", score_horizon=3)
    >>> elbo_options(cfg)
    {'resampling_gradient': 'score', 'score_baseline': 'none', 'score_horizon': 3}
    """
    return {
        "resampling_gradient": resampling_gradient(filter_cfg),
        "score_baseline": getattr(filter_cfg, "score_baseline", None) or "none",
        "score_horizon": getattr(filter_cfg, "score_horizon", None),
    }


PROPOSALS = ("flow", "bootstrap")
LINEAR_INITS = ("identity", "zero")


def dynamics_linear_weight(filter_cfg: Any, state_dim: int) -> torch.Tensor | None:
    """``filter.dynamics_linear_init``: the generic dynamics' mean network's starting linear part.

    ``identity`` (the default, ``None`` here) or ``zero``. With ``zero`` the mean starts at the
    state normaliser's shift; far outside the training states, where the MLP's tanh units
    saturate, a linear part that stays small pulls a state back, where one left near the
    identity barely does (``docs/online-learning-diagnosis.md``). Only the generic dynamics
    have this part: with ``filter.dynamics=known`` anything but ``identity`` is an error.

    >>> from types import SimpleNamespace
    >>> dynamics_linear_weight(SimpleNamespace(), 2) is None
    True
    >>> dynamics_linear_weight(SimpleNamespace(dynamics_linear_init="zero"), 2).tolist()
    [[0.0, 0.0], [0.0, 0.0]]
    """
    kind = getattr(filter_cfg, "dynamics_linear_init", None) or "identity"
    if kind not in LINEAR_INITS:
        raise ValueError(f"filter.dynamics_linear_init must be one of {list(LINEAR_INITS)}, got {kind!r}")
    if kind == "identity":
        return None
    if getattr(filter_cfg, "dynamics", "flow") == "known":
        raise ValueError(
            "filter.dynamics_linear_init applies to the generic dynamics; with dynamics=known use identity"
        )
    return torch.zeros(state_dim, state_dim)


def proposal_kind(filter_cfg: Any) -> str:
    """``filter.proposal``: ``flow`` (the learned conditional flow, the default) or ``bootstrap``.

    >>> from types import SimpleNamespace
    >>> proposal_kind(SimpleNamespace()), proposal_kind(SimpleNamespace(proposal="bootstrap"))
    ('flow', 'bootstrap')
    """
    kind = getattr(filter_cfg, "proposal", None) or "flow"
    if kind not in PROPOSALS:
        raise ValueError(f"filter.proposal must be one of {list(PROPOSALS)}, got {kind!r}")
    return kind


def make_filter(data: ExperimentData, filter_cfg: Any, num_particles: int) -> ParticleFilter:
    """The NF-DPF of an experiment; ``filter_cfg.measurement == "known"`` injects the
    true measurement form (sensor position and gain learned) on the tracking task, and with
    ``filter_cfg.dynamics == "known"`` the true dynamic form too (tracking: the turn learned;
    LGSSM: the linear Gaussian form, ``A`` and ``C`` learned). ``filter_cfg.proposal ==
    "bootstrap"`` proposes from the dynamics instead of a learned proposal."""
    states = data.pretrain.get("state")
    observations = data.pretrain.get("observation")
    dx, dy = states.shape[-1], observations.shape[-1]
    scale = _increment_scale(states)
    common = dict(
        num_particles=num_particles,
        hidden=tuple(filter_cfg.hidden),
        num_blocks=filter_cfg.num_blocks,
        dynamics_scale=scale,
        proposal_scale=scale,
        resampler=Resampler(
            filter_cfg.resampler,
            ess_threshold=filter_cfg.ess_threshold,
            soft_alpha=getattr(filter_cfg, "soft_alpha", None),
            record_ancestor_log_prob=resampling_gradient(filter_cfg) == "score",
        ),
        ensemble_size=data.ensemble_size,
        bootstrap=proposal_kind(filter_cfg) == "bootstrap",
        dynamics_linear_weight=dynamics_linear_weight(filter_cfg, dx),
    )
    dynamics = getattr(filter_cfg, "dynamics", "flow")
    if data.name == "tracking" and dynamics == "known":
        return _known_tracking_filter(data, filter_cfg, num_particles, common["resampler"])
    if data.name == "lgssm" and "known" in (dynamics, filter_cfg.measurement):
        return _known_lgssm_filter(data, filter_cfg, num_particles, common["resampler"])
    if data.name == "tracking":
        return _tracking_filter(data, filter_cfg, common)
    return nf_dpf(
        dx,
        dy,
        data.prior,
        state_normaliser=_standardiser(states),
        obs_normaliser=_standardiser(observations),
        **common,
    )


def _tracking_filter(data: ExperimentData, filter_cfg: Any, common: dict[str, Any]) -> ParticleFilter:
    """The tracking NF-DPF: generic networks, the measurement's physical form with
    ``filter.measurement=known``, and a defensive share with ``filter.defensive_fraction``
    (:func:`~oldpf_td.modules.defensive.defend`)."""
    states = data.pretrain.get("state")
    dx, dy = states.shape[-1], data.pretrain.get("observation").shape[-1]
    measurement = None
    if filter_cfg.measurement == "known":
        params = tracking_params("pretrain", data.variant)
        measurement = TrackingMeasurement(params, True, True, ensemble_size=data.ensemble_size)
    encoder = BearingEncoder()
    state_normaliser = (
        tracking_state_normaliser()
        if getattr(filter_cfg, "state_scaling", "data") == "fixed"
        else tracking_state_normaliser(states)
    )
    networks = dict(
        state_normaliser=state_normaliser,
        obs_normaliser=FixedAffine(torch.tensor([-60.0, 0.0]), torch.tensor([10.0, 1.0])),
        obs_encoder=encoder,
        obs_features=encoder.out_features,
        measurement=measurement,
    )
    fraction = getattr(filter_cfg, "defensive_fraction", None)
    if fraction:
        params = tracking_params("pretrain", data.variant)
        networks["defensive"] = (
            tracking_birth(params) if measurement is None else SensorInversionProposal(measurement)
        )
        networks.update(
            birth=tracking_birth(params), defensive_fraction=float(fraction), jump=float(filter_cfg.jump)
        )
    return nf_dpf(dx, dy, data.prior, **networks, **common)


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
    params = tracking_params("pretrain", data.variant)
    inflation = float(getattr(filter_cfg, "noise_inflation", 100.0))
    return build_filter(
        dynamics=TrackingDynamics(params, inflation, learn_turn=True, ensemble_size=data.ensemble_size),
        measurement=TrackingMeasurement(params),
        prior=data.prior,
        num_particles=num_particles,
        resampler=resampler,
    )


def _known_lgssm_filter(
    data: ExperimentData, filter_cfg: Any, num_particles: int, resampler: Resampler
) -> ParticleFilter:
    """``filter.dynamics=known`` and ``filter.measurement=known`` on the LGSSM: the linear
    Gaussian form with ``A`` and ``C`` learned from the pre-training model's values, the
    noise scales fixed at theirs, and the locally optimal proposal (no networks; the dynamics
    with ``filter.proposal=bootstrap``)."""
    if getattr(filter_cfg, "dynamics", "flow") != "known" or filter_cfg.measurement != "known":
        raise ValueError(
            "lgssm: filter.dynamics=known and filter.measurement=known go together (the linear "
            f"Gaussian form), got dynamics={getattr(filter_cfg, 'dynamics', 'flow')!r}, "
            f"measurement={filter_cfg.measurement!r}"
        )
    d = data.stream.get("state").shape[-1]
    dynamics, measurement = linear_gaussian_models(
        lgssm_params(d, "pretrain", data.variant), ensemble_size=data.ensemble_size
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


#: The learned components of a filter built by :func:`make_filter`, by name.
COMPONENTS = {
    "dynamics": ("propose", "dynamics"),
    "proposal": ("propose", "proposal"),
    "measurement": ("likelihood", "measurement"),
}


def learned_components(cfg: Any, method: str) -> list[str]:
    """The components ``method`` updates online (see :data:`COMPONENTS`).

    ``online_learn`` (default: all three) for every learning method; for the supervised
    ``oracle``, ``oracle_learn`` instead when it is set. Labels pin the state's coordinates,
    so the oracle can learn components that the ELBO alone would let drift.

    >>> from omegaconf import OmegaConf
    >>> cfg = OmegaConf.create({"online_learn": ["measurement"], "oracle_learn": None})
    >>> learned_components(cfg, "ol_dpf"), learned_components(cfg, "oracle")
    (['measurement'], ['measurement'])
    >>> cfg.oracle_learn = ["dynamics", "measurement"]
    >>> learned_components(cfg, "ol_dpf"), learned_components(cfg, "oracle")
    (['measurement'], ['dynamics', 'measurement'])
    """
    learn = cfg.get("online_learn", None)
    if method == "oracle" and cfg.get("oracle_learn", None) is not None:
        learn = cfg.get("oracle_learn")
    return list(COMPONENTS) if learn is None else list(learn)


@contextlib.contextmanager
def frozen_components(particle_filter: ParticleFilter, learn: Sequence[str]) -> Iterator[None]:
    """Within the block only the named components (see :data:`COMPONENTS`) learn.

    The other components' parameters get ``requires_grad=False`` (so no gradient:
    Adam/AdamW then leave them untouched, weight decay included) and are
    restored on exit.
    """
    unknown = set(learn) - set(COMPONENTS)
    if unknown:
        raise ValueError(f"unknown components {sorted(unknown)}; known: {sorted(COMPONENTS)}")
    frozen: list[nn.Parameter] = []
    for name, (module_name, attribute) in COMPONENTS.items():
        component = getattr(particle_filter.step.module[module_name], attribute, None)
        if name in learn or component is None:
            continue
        frozen += [p for p in component.parameters() if p.requires_grad]
    for parameter in frozen:
        parameter.requires_grad_(False)
    try:
        yield
    finally:
        for parameter in frozen:
            parameter.requires_grad_(True)


def set_online_hyperparameters(
    optimizer: torch.optim.Optimizer, lr: float | None = None, beta2: float | None = None
) -> None:
    """Learn online at ``lr``, with Adam's second-moment decay ``beta2``; ``None`` keeps the
    pre-training value (the paper's behaviour). The optimiser's state carries on.

    >>> opt = make_optimizer([nn.Parameter(torch.zeros(2))], lr=0.002)
    >>> set_online_hyperparameters(opt, lr=0.05, beta2=0.9)
    >>> opt.param_groups[0]["lr"], opt.param_groups[0]["betas"]
    (0.05, (0.9, 0.9))
    """
    if lr is not None and not lr > 0:
        raise ValueError(f"online_lr must be positive or null, got {lr!r}")
    if beta2 is not None and not 0.0 <= beta2 < 1.0:
        raise ValueError(f"online_beta2 must be in [0, 1) or null, got {beta2!r}")
    for group in optimizer.param_groups:
        if lr is not None:
            group["lr"] = lr
        if beta2 is not None:
            group["betas"] = (group["betas"][0], beta2)


def _set_online(optimizer: torch.optim.Optimizer, cfg: Any) -> None:
    set_online_hyperparameters(optimizer, cfg.get("online_lr"), cfg.get("online_beta2"))


def check_obs_norm_supported(experiment: str) -> None:
    """``online_obs_norm`` is for the linear Gaussian experiment only: the tracking bearing is an angle.

    >>> check_obs_norm_supported("tracking")
    Traceback (most recent call last):
        ...
    ValueError: online_obs_norm supports the lgssm experiment only, not 'tracking'
    """
    if experiment != "lgssm":
        raise ValueError(f"online_obs_norm supports the lgssm experiment only, not {experiment!r}")


def observation_norm(data: ExperimentData, enabled: bool) -> RunningObservationNorm | None:
    """The online re-normalisation of ``cfg.online_obs_norm`` (``None`` when off).

    It maps each stream's observations onto the pre-training observations' mean and
    standard deviation (see :mod:`oldpf_td.data.normalisation`); the linear
    Gaussian experiment only: the tracking bearing is an angle.

    >>> from types import SimpleNamespace
    >>> data = make_data(SimpleNamespace(name="lgssm", d=2, variant="paper"), [0], 30, 4, 5)
    >>> observation_norm(data, True).reference_std.shape, observation_norm(data, False)
    (torch.Size([2]), None)
    """
    if not enabled:
        return None
    check_obs_norm_supported(data.name)
    reference = _standardiser(data.pretrain.get("observation"))  # the filter's own normaliser
    return RunningObservationNorm(reference.shift, reference.scale)


def pretrain_replay(cfg: Any, data: ExperimentData, method: str, seed: int) -> PretrainReplay | None:
    """The replay of ``data``'s pre-training set that ``method`` learns from, or ``None``.

    ``cfg.replay.weight > 0`` gives every learning method (``ol_dpf``, ``oracle``,
    ``replay``) the same draws (a generator seeded with ``seed + 2``); the frozen filter
    takes none, and the several-starts methods refuse it.

    >>> from omegaconf import OmegaConf
    >>> from types import SimpleNamespace
    >>> cfg = OmegaConf.create({"replay": {"weight": 0.5, "batch_size": 1, "length": None}})
    >>> data = make_data(SimpleNamespace(name="lgssm", d=2, variant="code"), [0, 1], 30, 4, 5)
    >>> pretrain_replay(cfg, data, "ol_dpf", 0).sample().batch_size
    torch.Size([2, 5])
    >>> pretrain_replay(cfg, data, "pretrained", 0) is None
    True
    """
    options = cfg.get("replay") or {}
    weight = float(options.get("weight", 0.0) or 0.0)
    if weight == 0.0 or method == "pretrained":
        return None
    if method in STARTS_METHODS:
        raise ValueError(f"replay (replay.weight={weight}) is not supported with method {method!r}")
    return PretrainReplay(
        data.pretrain.to(torch.device(cfg.get("device", "cpu"))),
        weight,
        data.ensemble_size,
        batch_size=int(options.get("batch_size", 1)),
        length=options.get("length"),
        generator=torch.Generator().manual_seed(seed + 2),
    )


def label_rule(cfg: Any) -> dict[str, Any]:
    """The one label rule of ``cfg.labels`` (``every``, ``fraction`` or ``burst``) as keyword
    arguments of :func:`~oldpf_td.data.labels.label_mask`.

    >>> from omegaconf import OmegaConf
    >>> label_rule(OmegaConf.create({"labels": {"every": None, "fraction": 0.01, "burst": None}}))
    {'fraction': 0.01}
    """
    options = cfg.get("labels") or {}
    rule = {key: options.get(key) for key in ("every", "fraction", "burst") if options.get(key) is not None}
    if len(rule) != 1:
        raise ValueError(
            "method 'semi' needs exactly one of labels.every, labels.fraction, labels.burst; "
            f"got {rule or 'none'}"
        )
    if "burst" in rule:
        rule["burst"] = tuple(int(v) for v in rule["burst"])
    return rule


def semi_supervised(cfg: Any, data: ExperimentData, stream: TensorDictBase, seed: int):
    """``semi``'s stream (the labels of :func:`label_rule` under ``label``, the full truth kept
    for evaluation) and its loss options: the label scale is the pre-training states' one-step
    increment scale, the weight ``cfg.labels.weight``."""
    batch, steps = stream.batch_size
    mask = label_mask(batch, steps, generator=torch.Generator().manual_seed(seed + 3), **label_rule(cfg))
    scale = _increment_scale(data.pretrain.get("state")).to(stream.device)
    options = {"label_scale": scale, "weight": float((cfg.get("labels") or {}).get("weight", 1.0))}
    return with_labels(stream, mask, LABEL_KEY), {**options, "label_key": LABEL_KEY}


def summarise(errors: torch.Tensor, tail: int = 1000) -> dict[str, float]:
    """Pooled RMSE statistics (the paper's definition: mean and std over all per-step errors).

    >>> summarise(torch.tensor([[1.0, 3.0]]), tail=1)["rmse_final"]
    3.0
    """
    finite = errors[torch.isfinite(errors)]
    return {
        "rmse": finite.mean().item(),
        "rmse_std": finite.std().item() if finite.numel() > 1 else 0.0,
        "rmse_final": errors[:, -tail:].mean().item(),
    }


@dataclass
class Pretrained:
    """What :func:`pretrained_filter` returns: the data and the pre-trained filter.

    ``wall_time`` is the seconds this process spent getting the filter (training it, or
    loading it), ``loaded_from`` the file it was loaded from (``None``: trained here).
    """

    data: ExperimentData
    particle_filter: ParticleFilter
    optimizer: torch.optim.Optimizer
    losses: list[float]
    member_losses: list[list[float]]
    report: PretrainReport = dataclasses.field(default_factory=PretrainReport)
    wall_time: float = 0.0
    loaded_from: Path | None = None


def _untrained(cfg: Any) -> tuple[list[int], ExperimentData, ParticleFilter, torch.optim.Optimizer]:
    """The seeds, the data, and the filter and optimiser before pre-training."""
    seeds = list(cfg.get("seeds") or [cfg.seed])
    torch.manual_seed(seeds[0])
    data = experiment_data(cfg, seeds)
    particle_filter = make_filter(data, cfg.filter, cfg.num_particles).to(torch.device(cfg.device))
    return seeds, data, particle_filter, make_optimizer(particle_filter.parameters(), **dict(cfg.optimizer))


def pretrained_filter(cfg: Any) -> Pretrained:
    """Simulate ``cfg``'s data and pre-train its filter (the start of :func:`run_experiment`).

    The optimiser is returned with its state, as the online methods carry it on.
    ``cfg.pretrain.learn`` names the components pre-training updates (``None``: all of
    :data:`COMPONENTS`); ``cfg.pretrain.keep_best`` ends each seed at its lowest loss.
    """
    started = time.perf_counter()
    seeds, data, particle_filter, optimizer = _untrained(cfg)
    device = torch.device(cfg.device)
    ensemble = data.ensemble_size
    member_losses: list[list[float]] = []
    learn = cfg.pretrain.get("learn")
    converged, train, validation = converged_profile(cfg.pretrain, data)
    report = PretrainReport()
    with frozen_components(particle_filter, list(COMPONENTS) if learn is None else list(learn)):
        losses = pretrain(
            particle_filter,
            train.to(device),
            optimizer,
            epochs=cfg.pretrain.epochs,
            batch_size=cfg.pretrain.batch_size,
            grad_clip=cfg.grad_clip,
            ensemble_size=ensemble,
            generator=torch.Generator().manual_seed(seeds[0]),
            chunk_size=cfg.pretrain.get("chunk_size"),
            member_losses=member_losses,
            keep_best=bool(cfg.pretrain.get("keep_best", False)),
            converged=converged,
            validation=None if validation is None else validation.to(device),
            report=report,
            objective=cfg.pretrain.get("objective", "filter") or "filter",
        )
    wall_time = time.perf_counter() - started
    return Pretrained(data, particle_filter, optimizer, losses, member_losses, report, wall_time)


#: The file in ``checkpoint_dir`` holding the pre-trained filter the methods start from.
PRETRAINED_FILE = "pretraining.pt"  # not a method name: the methods' checkpoints are <method>.pt
#: The config entries pre-training depends on: a saved pre-trained filter is reused while they stay.
PRETRAIN_CONFIG_KEYS = (
    "experiment",
    "filter",
    "optimizer",
    "pretrain",
    "num_particles",
    "seed",
    "seeds",
    "grad_clip",
    "device",
)


def pretrain_config(cfg: Any) -> dict[str, Any]:
    """The entries of ``cfg`` that pre-training depends on, flattened to dotted names.

    >>> from omegaconf import OmegaConf
    >>> pretrain_config(OmegaConf.create({"seed": 0, "pretrain": {"epochs": 1}, "steps": 9}))
    {'pretrain.epochs': 1, 'seed': 0}
    """
    from omegaconf import OmegaConf

    flat: dict[str, Any] = {}

    def walk(name: str, value: Any) -> None:
        if not isinstance(value, dict):
            flat[name] = value
            return
        for key, inner in value.items():
            walk(f"{name}.{key}", inner)

    container = OmegaConf.to_container(cfg, resolve=True)
    for key in PRETRAIN_CONFIG_KEYS:
        if key in container:
            walk(key, container[key])
    return dict(sorted(flat.items()))


def saved_pretraining(cfg: Any) -> Pretrained:
    """:func:`pretrained_filter`, saved once: with ``cfg.checkpoint_dir`` the pre-trained filter
    and optimiser are written to :data:`PRETRAINED_FILE` there, and a resume
    (``cfg.resume``) loads them instead of training again.

    Raises:
        oldpf_td.checkpoints.SetupMismatchError: the saved filter was pre-trained with
            another config (:func:`pretrain_config`) or has another structure; the message
            lists each differing entry.
    """
    folder = cfg.get("checkpoint_dir")
    if folder is None:
        return pretrained_filter(cfg)
    path = Path(folder) / PRETRAINED_FILE
    if cfg.get("resume", False) and path.exists():
        return _load_pretrained(cfg, path)
    pre = pretrained_filter(cfg)
    state = {
        "setup": _pretrain_setup(cfg, pre.particle_filter),
        "model": pre.particle_filter.state_dict(),
        "optimizer": pre.optimizer.state_dict(),
        "losses": pre.losses,
        "member_losses": pre.member_losses,
        "report": dataclasses.asdict(pre.report),
    }
    write_checkpoint(path, state)
    return pre


def _pretrain_setup(cfg: Any, particle_filter: ParticleFilter) -> dict[str, Any]:
    return {**pretrain_config(cfg), "filter structure": module_structure(particle_filter)}


def _load_pretrained(cfg: Any, path: Path) -> Pretrained:
    started = time.perf_counter()
    state = read_checkpoint(path)
    _, data, particle_filter, optimizer = _untrained(cfg)
    problems = setup_differences(state["setup"], _pretrain_setup(cfg, particle_filter))
    if problems:
        raise SetupMismatchError(
            f"pre-trained filter {path} was saved with another pre-training config; not loaded "
            "(resume=false pre-trains afresh):\n  " + "\n  ".join(problems)
        )
    particle_filter.load_state_dict(state["model"])
    optimizer.load_state_dict(state["optimizer"])
    report = PretrainReport(**state["report"])
    wall_time = time.perf_counter() - started
    return Pretrained(
        data, particle_filter, optimizer, state["losses"], state["member_losses"], report, wall_time, path
    )


#: ``pretrain.profile``: ``paper`` (the published 50-step protocol) or ``converged``.
PRETRAIN_PROFILES = ("paper", "converged")


def converged_profile(
    pretrain_cfg: Any, data: ExperimentData
) -> tuple[ConvergedOptions | None, TensorDictBase, TensorDictBase | None]:
    """``(options, training set, validation set)`` of a ``pretrain`` config section.

    ``profile=paper`` trains on every trajectory, with no options or validation set;
    ``profile=converged`` holds out the last ``validation_fraction`` of each seed's
    trajectories (the member-contiguous layout of :func:`make_data` is kept in both sets).

    >>> from types import SimpleNamespace
    >>> from omegaconf import OmegaConf
    >>> data = make_data(SimpleNamespace(name="lgssm", d=2, variant="code"), [0, 1], 30, 10, 5)
    >>> cfg = OmegaConf.create({"profile": "converged", "validation_fraction": 0.2})
    >>> options, train, validation = converged_profile(cfg, data)
    >>> train.batch_size, validation.batch_size
    (torch.Size([16, 5]), torch.Size([4, 5]))
    """
    profile = pretrain_cfg.get("profile", "paper") or "paper"
    if profile not in PRETRAIN_PROFILES:
        raise ValueError(f"pretrain.profile must be one of {list(PRETRAIN_PROFILES)}, got {profile!r}")
    if profile == "paper":
        return None, data.pretrain, None
    fields = {f.name for f in dataclasses.fields(ConvergedOptions)}
    options = ConvergedOptions(**{k: v for k, v in pretrain_cfg.items() if k in fields})
    members = data.num_seeds
    per_member = data.pretrain.batch_size[0] // members
    held = max(1, round(options.validation_fraction * per_member))
    if held >= per_member:
        raise ValueError(
            f"pretrain.validation_fraction={options.validation_fraction} leaves no training trajectory "
            f"of {per_member} per seed"
        )
    rows = torch.arange(data.pretrain.batch_size[0]).reshape(members, per_member)
    train = data.pretrain[rows[:, : per_member - held].reshape(-1)]
    validation = data.pretrain[rows[:, per_member - held :].reshape(-1)]
    return options, train, validation


@dataclass
class _OnlinePlan:
    """What one online method runs: the filter, its optimiser, the stream and the member count."""

    particle_filter: ParticleFilter
    optimizer: torch.optim.Optimizer
    stream: TensorDictBase
    ensemble: int | None
    method: str
    candidates: int = 1


def _plan_starts(
    cfg: Any, data: ExperimentData, pretrained: ParticleFilter, stream: TensorDictBase, method: str
) -> _OnlinePlan:
    """``ol_dpf_starts`` / ``oracle_starts``: ``C = 1 + len(cfg.turn_starts)`` candidates per
    seed, each learning by ``method`` (a fresh optimiser) on its own copy of the stream; see
    :mod:`oldpf_td.multistart`."""
    starts = list(cfg.get("turn_starts") or [])
    if not starts:
        raise ValueError(f"method '{method}_starts' needs turn_starts, a non-empty list of turn constants")
    candidates, members = 1 + len(starts), data.num_seeds
    wide_data = dataclasses.replace(data, num_seeds=members * candidates)
    device = next(pretrained.parameters()).device
    wide = make_filter(wide_data, cfg.filter, cfg.num_particles).to(device)
    widen_to_starts(pretrained, wide, members, starts)
    optimizer = make_optimizer(wide.parameters(), **dict(cfg.optimizer))
    _set_online(optimizer, cfg)
    return _OnlinePlan(
        wide, optimizer, replicate_streams(stream, candidates), members * candidates, method, candidates
    )


def run_experiment(cfg: Any, logger=None, progress: bool = False) -> dict[str, dict[str, Any]]:
    """Pre-train once, then run each method of ``cfg.methods`` online from the same
    pre-trained filter, optimiser state and random seed.

    Besides the learner's methods, ``ol_dpf_starts`` runs ``ol_dpf`` from the pre-trained
    turn constant and from each of ``cfg.turn_starts`` (tracking with
    ``filter.dynamics=known``) and follows the candidate with the best discounted ELBO
    (``cfg.start_forget`` per window; :func:`~oldpf_td.selection.select_by_evidence`);
    ``oracle_starts`` does the same with the oracle, following the lowest discounted error.

    A :class:`~oldpf_td.training.NonFiniteError` in one method stops the run,
    unless ``cfg.record_nonfinite`` is true: then that method's entry is
    ``{"stopped": message}`` and the other methods still run.

    Returns:
        per method: pooled RMSE (and std), final-``tail`` RMSE, mean ESS (over every filter
        run, so over all candidates of a several-starts method), mean ELBO per window, wall
        time, the per-step errors ``(B, T)`` (under ``"errors"``), each filter's ELBO
        per window ``(B, K)`` (``"window_evidence"``; for the several-starts methods the
        followed candidate's, with every candidate's ``(B x C, K)`` under
        ``"candidate_window_evidence"`` and the choices ``(B, K)`` under ``"choices"``),
        per-window metrics and every
        pre-training loss (``"pretrain_losses"``, summed over the seeds, and
        ``"pretrain_member_losses"``, per step a list of each seed's loss; the same
        for all methods).
    """
    for method in cfg.methods:
        if method not in EXPERIMENT_METHODS:
            raise ValueError(f"unknown method {method!r}; known: {list(EXPERIMENT_METHODS)}")
    seeds = list(cfg.get("seeds") or [cfg.seed])
    pre = saved_pretraining(cfg)
    data, particle_filter, optimizer, losses = pre.data, pre.particle_filter, pre.optimizer, pre.losses
    ensemble = data.ensemble_size
    stream = data.stream.to(torch.device(cfg.device))
    pretraining = {
        "pretrain_losses": losses,
        "pretrain_member_losses": pre.member_losses,
        "pretrain_summary": pre.report.summary() if pre.report.validation else None,
        "pretrain_wall_time": pre.wall_time,
        "pretrain_loaded_from": None if pre.loaded_from is None else str(pre.loaded_from),
    }
    if logger is not None:
        for i, value in enumerate(losses):
            logger.log_scalar("pretrain/loss", value, step=i)
    model_state = copy.deepcopy(particle_filter.state_dict())
    optimizer_state = copy.deepcopy(optimizer.state_dict())
    results: dict[str, dict[str, Any]] = {}
    for method in cfg.methods:
        particle_filter.load_state_dict(model_state)
        if cfg.get("reset_optimizer", False):
            optimizer = make_optimizer(particle_filter.parameters(), **dict(cfg.optimizer))
        else:
            # A copy: ``load_state_dict`` keeps the given moment tensors, which the method's
            # steps would then update in place for the methods after it.
            optimizer.load_state_dict(copy.deepcopy(optimizer_state))
        _set_online(optimizer, cfg)
        torch.manual_seed(seeds[0] + 1)
        plan, loss_options = _OnlinePlan(particle_filter, optimizer, stream, ensemble, method), None
        if method == "semi":
            plan.stream, loss_options = semi_supervised(cfg, data, stream, seeds[0])
        if method in STARTS_METHODS:
            plan = _plan_starts(cfg, data, particle_filter, stream, method.removesuffix("_starts"))
        checkpoint_dir = cfg.get("checkpoint_dir")
        learner = OnlineLearner(
            plan.particle_filter,
            plan.method,
            None if method == "pretrained" else plan.optimizer,
            window_length=cfg.window_length,
            steps_per_window=cfg.steps_per_window,
            grad_clip=cfg.grad_clip,
            ensemble_size=plan.ensemble,
            logger=logger,
            checkpoint_path=None if checkpoint_dir is None else Path(checkpoint_dir) / f"{method}.pt",
            checkpoint_every=cfg.get("checkpoint_every", 50),
            observation_norm=observation_norm(data, bool(cfg.get("online_obs_norm", False))),
            anchor_rate=float(cfg.get("anchor_rate", 0.0)),
            elbo_options=elbo_options(cfg.filter),
            replay=pretrain_replay(cfg, data, method, seeds[0]),
            loss_options=loss_options,
        )
        try:
            with frozen_components(plan.particle_filter, learned_components(cfg, plan.method)):
                run = learner.run(plan.stream, progress=progress, resume=bool(cfg.get("resume", False)))
        except NonFiniteError as error:
            if not cfg.get("record_nonfinite", False):
                raise
            results[method] = {"stopped": str(error), **pretraining}
            continue
        errors, window_evidence, extra = run.errors.cpu(), run.evidence.cpu(), {}
        evidence = [m["log_evidence"] for m in run.metrics]
        log_evidence = sum(evidence) / len(evidence)
        if plan.candidates > 1:
            scores = window_evidence
            if plan.method == "oracle":  # the oracle knows the truth: it follows the lowest past error
                scores = window_scores_from_errors(errors, cfg.window_length)
            selection = select_by_evidence(
                scores, errors, cfg.window_length, plan.candidates, float(cfg.get("start_forget", 0.9))
            )
            extra = {"choices": selection.choices, "candidate_window_evidence": window_evidence}
            errors, window_evidence = selection.errors, followed_windows(window_evidence, selection.choices)
            log_evidence = window_evidence.nanmean().item()  # the followed candidate's, not all candidates'
        ess = [m["ess"] for m in run.metrics]
        results[method] = {
            **summarise(errors),
            "ess": sum(ess) / len(ess),
            "log_evidence": log_evidence,
            "wall_time": run.wall_time,
            "pretrain_loss": losses[-1] if losses else math.nan,
            **pretraining,
            "errors": errors,
            "window_evidence": window_evidence,
            "metrics": run.metrics,
            **extra,
        }
    return results
