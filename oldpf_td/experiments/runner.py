"""The paper's two experiments end to end: the online methods over a pre-trained filter, and
their summary. The examples and the benchmarks call :func:`run_experiment` with a hydra config
(see ``configs/``).

The parts it composes live in their own modules: the task registry and the tasks' data in
:mod:`oldpf_td.experiments.registry`, the filters built from a config in
:mod:`oldpf_td.experiments.filters_from_config`,
pre-training (saved once) in :mod:`oldpf_td.experiments.run_pretraining`.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase

from oldpf_td.addons.anchor import ParameterAnchor
from oldpf_td.addons.gate import EvidenceGate
from oldpf_td.addons.inflation import WidthSearch
from oldpf_td.addons.multistart import replicate_streams, widen_to_starts
from oldpf_td.addons.replay import PretrainReplay, SupervisedReplay
from oldpf_td.addons.selection import followed_windows, select_by_evidence, window_scores_from_errors
from oldpf_td.data.labels import LABEL_KEY, label_mask, with_labels
from oldpf_td.data.normalisation import RunningObservationNorm
from oldpf_td.experiments.filters_from_config import (
    elbo_options,
    frozen_components,
    increment_scale,
    learned_components,
    make_filter,
    standardiser,
)
from oldpf_td.experiments.registry import get_task, task_names
from oldpf_td.experiments.run_pretraining import (
    saved_pretraining,
)
from oldpf_td.experiments.task_types import ExperimentData
from oldpf_td.methods import get_method, method_names
from oldpf_td.modules.filter import ParticleFilter
from oldpf_td.online import LearningOptions, OnlineLearner, Recording
from oldpf_td.optim import NonFiniteError, make_optimizer

__all__ = [
    "LABEL_SCALES",
    "PAPER_METHODS",
    "STARTS_METHODS",
    "check_obs_norm_supported",
    "experiment_methods",
    "label_scale",
    "observation_norm",
    "pretrain_replay",
    "run_experiment",
    "set_online_hyperparameters",
    "summarise",
    "width_search",
]


#: ``ol_dpf`` and the oracle from several starts of the turn constant (see :func:`run_experiment`).
STARTS_METHODS = ("ol_dpf_starts", "oracle_starts")
#: The paper's three methods (the default of every run config).
PAPER_METHODS = ("pretrained", "ol_dpf", "oracle")


def experiment_methods() -> tuple[str, ...]:
    """The methods a config may name: the registry's (:func:`~oldpf_td.methods.method_names`,
    read at the call, so a method added with :func:`~oldpf_td.methods.register_method` runs
    from a config) and :data:`STARTS_METHODS`.

    >>> {"pretrained", "ol_dpf", "oracle", "ol_dpf_starts"} <= set(experiment_methods())
    True
    """
    return (*method_names(), *STARTS_METHODS)


def set_online_hyperparameters(
    optimizer: torch.optim.Optimizer, lr: float | None = None, beta2: float | None = None
) -> None:
    """Learn online at ``lr``, with Adam's second-moment decay ``beta2``; ``None`` keeps the
    pre-training value (the paper's behaviour). The optimiser's state carries on.

    >>> from torch import nn
    >>> opt = make_optimizer([nn.Parameter(torch.zeros(2))], lr=0.002)
    >>> set_online_hyperparameters(opt, lr=0.05, beta2=0.9)
    >>> opt.param_groups[0]["lr"], opt.param_groups[0]["betas"]
    (0.05, (0.9, 0.9))
    """
    if lr is not None and not lr > 0:
        raise ValueError(f"online.lr must be positive or null, got {lr!r}")
    if beta2 is not None and not 0.0 <= beta2 < 1.0:
        raise ValueError(f"online.beta2 must be in [0, 1) or null, got {beta2!r}")
    for group in optimizer.param_groups:
        if lr is not None:
            group["lr"] = lr
        if beta2 is not None:
            group["betas"] = (group["betas"][0], beta2)


def online_draw_seed(cfg: Any, seeds: list[int]) -> int:
    """The seed of the online filters' random draws: ``cfg.runtime.draw_seed``, or the first seed + 1.

    Every method of a run starts from it, so the methods share their draws (common random
    numbers); another ``runtime.draw_seed`` on the same data measures the filter's own Monte Carlo
    spread.

    >>> from types import SimpleNamespace
    >>> online_draw_seed(SimpleNamespace(runtime=SimpleNamespace(draw_seed=None)), [3, 4])
    4
    >>> online_draw_seed(SimpleNamespace(runtime=SimpleNamespace(draw_seed=7)), [3])
    7
    """
    return seeds[0] + 1 if cfg.runtime.draw_seed is None else int(cfg.runtime.draw_seed)


def _set_online(optimizer: torch.optim.Optimizer, cfg: Any) -> None:
    set_online_hyperparameters(optimizer, cfg.online.lr, cfg.online.beta2)


def check_obs_norm_supported(experiment: str) -> None:
    """``study.obs_norm`` is for the tasks registered with ``obs_norm=True``
    (:attr:`~oldpf_td.experiments.task_types.Task.obs_norm`): the linear Gaussian experiment, not tracking,
    whose bearing is an angle.

    >>> check_obs_norm_supported("lgssm")
    >>> check_obs_norm_supported("tracking")
    Traceback (most recent call last):
        ...
    ValueError: study.obs_norm supports the lgssm experiment only, not 'tracking'
    """
    if get_task(experiment).obs_norm:
        return
    supported = [name for name in task_names() if get_task(name).obs_norm]
    which = f"the {supported[0]} experiment" if len(supported) == 1 else f"the experiments {supported}"
    raise ValueError(f"study.obs_norm supports {which} only, not {experiment!r}")


def observation_norm(data: ExperimentData, enabled: bool) -> RunningObservationNorm | None:
    """The online re-normalisation of ``cfg.study.obs_norm`` (``None`` when off).

    It maps each stream's observations onto the pre-training observations' mean and
    standard deviation (see :mod:`oldpf_td.data.normalisation`); for the tasks that support
    it only (:func:`check_obs_norm_supported`): the tracking bearing is an angle.

    >>> from types import SimpleNamespace
    >>> from oldpf_td.experiments.registry import make_data
    >>> data = make_data(SimpleNamespace(name="lgssm", d=2, variant="paper"), [0], 30, 4, 5)
    >>> observation_norm(data, True).reference_std.shape, observation_norm(data, False)
    (torch.Size([2]), None)
    """
    if not enabled:
        return None
    check_obs_norm_supported(data.name)
    reference = standardiser(data.pretrain.get("observation"))  # the filter's own normaliser
    return RunningObservationNorm(reference.shift, reference.scale)


def _learns(method: str) -> bool:
    """Whether ``method`` (a several-starts one by its base method) learns online."""
    return get_method(method.removesuffix("_starts")).learns


def evidence_gate(cfg: Any, method: str) -> list[EvidenceGate]:
    """The evidence gate ``method`` learns behind (``cfg.online.gate``), as a plug-in list.

    >>> from omegaconf import OmegaConf
    >>> options = {"enabled": True, "threshold": 3, "discount": 0.95, "min_windows": 5}
    >>> options.update(shrink=0.5, grow=2)
    >>> cfg = OmegaConf.create({"online": {"gate": options}})
    >>> [type(p).__name__ for p in evidence_gate(cfg, "ol_dpf")], evidence_gate(cfg, "pretrained")
    (['EvidenceGate'], [])
    """
    options = cfg.online.gate
    if not options.enabled or not _learns(method):
        return []
    keys = ("threshold", "discount", "min_windows", "shrink", "grow")
    return [EvidenceGate(**{key: float(options[key]) for key in keys})]


def width_search(cfg: Any, method: str, seed: int) -> list[WidthSearch]:
    """The online search of the dynamics noise's width that ``method`` runs with
    (``cfg.online.width_search``), as a plug-in list (none for a method that does not learn).

    >>> from omegaconf import OmegaConf
    >>> options = {"enabled": True, "steps": [0.5, 2], "every": 50, "history": 25}
    >>> cfg = OmegaConf.create({"online": {"width_search": options}})
    >>> [type(p).__name__ for p in width_search(cfg, "ol_dpf", 0)], width_search(cfg, "pretrained", 0)
    (['WidthSearch'], [])
    """
    options = cfg.online.width_search
    if not options.enabled or not _learns(method):
        return []
    steps = [float(v) for v in options.steps]
    return [WidthSearch(steps, every=int(options.every), history=int(options.history), seed=seed + 3)]


def pretrain_replay(cfg: Any, data: ExperimentData, method: str, seed: int) -> PretrainReplay | None:
    """The replay of ``data``'s pre-training set that ``method`` learns from, or ``None``.

    ``cfg.study.replay.weight > 0`` gives every learning method (``ol_dpf``, ``oracle``,
    ``replay``) the same draws (a generator seeded with ``seed + 2``); the frozen filter
    takes none, and the several-starts methods refuse it.

    >>> from omegaconf import OmegaConf
    >>> from types import SimpleNamespace
    >>> replay = {"weight": 0.5, "batch_size": 1, "length": None}
    >>> cfg = OmegaConf.create({"study": {"replay": replay}, "runtime": {"device": "cpu"}})
    >>> from oldpf_td.experiments.registry import make_data
    >>> data = make_data(SimpleNamespace(name="lgssm", d=2, variant="code"), [0, 1], 30, 4, 5)
    >>> pretrain_replay(cfg, data, "ol_dpf", 0).sample().batch_size
    torch.Size([2, 5])
    >>> pretrain_replay(cfg, data, "pretrained", 0) is None
    True
    """
    options = cfg.study.replay
    weight = float(options.weight)
    if weight == 0.0 or method == "pretrained":
        return None
    if method in STARTS_METHODS:
        raise ValueError(f"replay (replay.weight={weight}) is not supported with method {method!r}")
    return PretrainReplay(
        data.pretrain.to(torch.device(cfg.runtime.device)),
        weight,
        data.ensemble_size,
        batch_size=int(options.batch_size),
        length=options.length,
        generator=torch.Generator().manual_seed(seed + 2),
    )


def label_rule(cfg: Any) -> dict[str, Any]:
    """The one label rule of ``cfg.online.labels`` (``every``, ``fraction`` or ``burst``) as keyword
    arguments of :func:`~oldpf_td.data.labels.label_mask`.

    >>> from omegaconf import OmegaConf
    >>> label_rule(OmegaConf.create({"online": {"labels": {"every": None, "fraction": 0.01, "burst": None}}}))
    {'fraction': 0.01}
    """
    options = cfg.online.labels
    rule = {key: options[key] for key in ("every", "fraction", "burst") if options[key] is not None}
    if len(rule) != 1:
        raise ValueError(
            "method 'semi' needs exactly one of labels.every, labels.fraction, labels.burst; "
            f"got {rule or 'none'}"
        )
    if "burst" in rule:
        rule["burst"] = tuple(int(v) for v in rule["burst"])
    return rule


#: ``online.labels.scale``: how the label score standardises the state (see :func:`label_scale`).
LABEL_SCALES = ("shared", "per_coordinate")


def label_scale(states: torch.Tensor, kind: str = "per_coordinate") -> torch.Tensor:
    """The label score's scale from pre-training states ``(..., T, d_x)``, in the state's units.

    ``per_coordinate`` (the default): each coordinate's one-step increment std (floored at
    ``1e-3``), so each coordinate is scored in its own units; a coordinate that barely moves
    in pre-training (the tracking task's turn constant) then weighs most (``online.labels.score=robust``
    bounds its gradient). ``shared``: one scale, the root mean square of those stds, so the score
    is the Euclidean error, the geometry of the RMSE and of the oracle's loss (it mixes the
    coordinates' units, as the RMSE does).

    >>> moving = torch.tensor([0.0, 1.0, 3.0, 4.0, 6.0])  # increments 1, 2, 1, 2: std 0.5774
    >>> states = torch.stack([moving, torch.zeros(5)], -1)[None]  # (1, 5, 2); the second stays
    >>> [round(v, 4) for v in label_scale(states, "per_coordinate").tolist()]
    [0.5774, 0.001]
    >>> round(label_scale(states, "shared").item(), 4)
    0.4082
    """
    if kind not in LABEL_SCALES:
        raise ValueError(f"online.labels.scale must be one of {list(LABEL_SCALES)}, got {kind!r}")
    per_coordinate = increment_scale(states)
    return per_coordinate if kind == "per_coordinate" else per_coordinate.square().mean().sqrt()


def semi_supervised(cfg: Any, data: ExperimentData, stream: TensorDictBase, seed: int):
    """``semi``'s stream (the labels of :func:`label_rule` under ``label``, the full truth kept
    for evaluation) and its loss options: the label scale from the pre-training states'
    one-step increments (:func:`label_scale`, ``cfg.online.labels.scale``), the weight
    ``cfg.online.labels.weight``, the score ``cfg.online.labels.score`` and whether the cloud is conditioned
    on the labels, ``cfg.online.labels.assimilate``."""
    batch, steps = stream.batch_size
    mask = label_mask(batch, steps, generator=torch.Generator().manual_seed(seed + 3), **label_rule(cfg))
    labels = cfg.online.labels
    kind = labels.scale
    scale = label_scale(data.pretrain.get("state"), kind).to(stream.device)
    options = {
        "label_scale": scale,
        "weight": float(labels.weight),
        "score": labels.score,
        "assimilate": bool(labels.assimilate),
    }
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
    """``ol_dpf_starts`` / ``oracle_starts``: ``C = 1 + len(cfg.study.turn_starts)`` candidates per
    seed, each learning by ``method`` (a fresh optimiser) on its own copy of the stream; see
    :mod:`oldpf_td.addons.multistart`."""
    starts = list(cfg.study.turn_starts)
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


def _pretrain_summary(pre: Any) -> str | None:
    """The pre-training report's summary (``None`` without validation), and the inflation's."""
    lines = [pre.report.summary()] if pre.report.validation else []
    if pre.inflation is not None:
        lines.append(pre.inflation.summary())
    return "\n".join(lines) or None


def run_experiment(cfg: Any, logger=None, progress: bool = False) -> dict[str, dict[str, Any]]:
    """Pre-train once, then run each method of ``cfg.methods`` online from the same
    pre-trained filter, optimiser state and random seed.

    Besides the learner's methods, ``ol_dpf_starts`` runs ``ol_dpf`` from the pre-trained
    turn constant and from each of ``cfg.study.turn_starts`` (tracking with
    ``filter.dynamics=known``) and follows the candidate with the best discounted ELBO
    (``cfg.study.start_forget`` per window; :func:`~oldpf_td.addons.selection.select_by_evidence`);
    ``oracle_starts`` does the same with the oracle, following the lowest discounted error.

    A :class:`~oldpf_td.optim.NonFiniteError` in one method stops the run,
    unless ``cfg.runtime.record_nonfinite`` is true: then that method's entry is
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
    known = experiment_methods()
    for method in cfg.methods:
        if method not in known:
            raise ValueError(f"unknown method {method!r}; known: {list(known)}")
    seeds = list(cfg.seeds or [cfg.seed])
    pre = saved_pretraining(cfg)
    data, particle_filter, optimizer, losses = pre.data, pre.particle_filter, pre.optimizer, pre.losses
    ensemble = data.ensemble_size
    stream = data.stream.to(torch.device(cfg.runtime.device))
    pretraining = {
        "pretrain_losses": losses,
        "pretrain_member_losses": pre.member_losses,
        "pretrain_summary": _pretrain_summary(pre),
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
        if cfg.online.reset_optimizer:
            optimizer = make_optimizer(particle_filter.parameters(), **dict(cfg.optimizer))
        else:
            # A copy: ``load_state_dict`` keeps the given moment tensors, which the method's
            # steps would then update in place for the methods after it.
            optimizer.load_state_dict(copy.deepcopy(optimizer_state))
        _set_online(optimizer, cfg)
        torch.manual_seed(online_draw_seed(cfg, seeds))
        plan, loss_options = _OnlinePlan(particle_filter, optimizer, stream, ensemble, method), None
        if method == "semi":
            plan.stream, loss_options = semi_supervised(cfg, data, stream, seeds[0])
        if method in STARTS_METHODS:
            plan = _plan_starts(cfg, data, particle_filter, stream, method.removesuffix("_starts"))
        checkpoint_dir = cfg.runtime.checkpoint_dir
        anchor_rate, replay = float(cfg.study.anchor_rate), pretrain_replay(cfg, data, method, seeds[0])
        plugins = [] if anchor_rate == 0.0 else [ParameterAnchor(anchor_rate)]
        plugins += [] if replay is None else [SupervisedReplay(replay)]
        plugins += evidence_gate(cfg, method) + width_search(cfg, method, seeds[0])
        learner = OnlineLearner(
            plan.particle_filter,
            plan.method,
            None if method == "pretrained" else plan.optimizer,
            window_length=cfg.online.window_length,
            options=LearningOptions(
                steps_per_window=cfg.online.steps_per_window,
                grad_clip=cfg.online.grad_clip,
                ensemble_size=plan.ensemble,
                observation_norm=observation_norm(data, cfg.study.obs_norm),
                elbo_options=elbo_options(cfg.filter),
                loss_options=loss_options,
            ),
            records=Recording(
                logger=logger,
                checkpoint_path=None if checkpoint_dir is None else Path(checkpoint_dir) / f"{method}.pt",
                checkpoint_every=cfg.runtime.checkpoint_every,
            ),
            plugins=plugins,
        )
        try:
            with frozen_components(plan.particle_filter, learned_components(cfg, plan.method)):
                run = learner.run(plan.stream, progress=progress, resume=cfg.runtime.resume)
        except NonFiniteError as error:
            if not cfg.runtime.record_nonfinite:
                raise
            results[method] = {"stopped": str(error), **pretraining}
            continue
        errors, window_evidence, extra = run.errors.cpu(), run.evidence.cpu(), {}
        evidence = [m["log_evidence"] for m in run.metrics]
        log_evidence = sum(evidence) / len(evidence)
        if plan.candidates > 1:
            scores = window_evidence
            if plan.method == "oracle":  # the oracle knows the truth: it follows the lowest past error
                scores = window_scores_from_errors(errors, cfg.online.window_length)
            selection = select_by_evidence(
                scores, errors, cfg.online.window_length, plan.candidates, float(cfg.study.start_forget)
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
