"""Pre-training a run's filter from its config, saved once and reused on resume."""

from __future__ import annotations

import contextlib
import dataclasses
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase

from oldpf_td.addons.inflation import InflationChoice, calibrate_inflation, dynamics_noises
from oldpf_td.checkpoints import (
    SetupMismatchError,
    module_structure,
    read_checkpoint,
    setup_differences,
    write_checkpoint,
)
from oldpf_td.experiments.filters_from_config import COMPONENTS, frozen_components, make_filter
from oldpf_td.experiments.registry import experiment_data
from oldpf_td.experiments.task_types import ExperimentData
from oldpf_td.modules.filter import ParticleFilter
from oldpf_td.offline import pretrain
from oldpf_td.offline_profile import ConvergedOptions, NoProgressError, PretrainReport
from oldpf_td.optim import make_optimizer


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
    inflation: InflationChoice | None = None


def _untrained(cfg: Any) -> tuple[list[int], ExperimentData, ParticleFilter, torch.optim.Optimizer]:
    """The seeds, the data, and the filter and optimiser before pre-training."""
    seeds = list(cfg.seeds or [cfg.seed])
    torch.manual_seed(seeds[0])
    data = experiment_data(cfg, seeds)
    particle_filter = make_filter(data, cfg.filter, cfg.num_particles).to(torch.device(cfg.runtime.device))
    return seeds, data, particle_filter, make_optimizer(particle_filter.parameters(), **dict(cfg.optimizer))


@contextlib.contextmanager
def _seeds_named(seeds: list[int]) -> Iterator[None]:
    """A :class:`NoProgressError` raised inside names the seeds of its members."""
    try:
        yield
    except NoProgressError as error:
        raise NoProgressError(f"{error} (member i is the seed seeds[i], seeds = {seeds})") from error


def pretrained_filter(cfg: Any) -> Pretrained:
    """Simulate ``cfg``'s data and pre-train its filter (the start of :func:`run_experiment`).

    The optimiser is returned with its state, as the online methods carry it on.
    ``cfg.pretrain.learn`` names the components pre-training updates (``None``: all of
    :data:`COMPONENTS`); ``cfg.pretrain.keep_best`` ends each seed at its lowest loss.
    """
    started = time.perf_counter()
    seeds, data, particle_filter, optimizer = _untrained(cfg)
    device = torch.device(cfg.runtime.device)
    ensemble = data.ensemble_size
    member_losses: list[list[float]] = []
    learn = cfg.pretrain.learn
    converged, train, validation = converged_profile(cfg.pretrain, data)
    report = PretrainReport()
    with (
        frozen_components(particle_filter, list(COMPONENTS) if learn is None else list(learn)),
        _seeds_named(seeds),
    ):
        losses = pretrain(
            particle_filter,
            train.to(device),
            optimizer,
            epochs=cfg.pretrain.epochs,
            batch_size=cfg.pretrain.batch_size,
            grad_clip=cfg.online.grad_clip,
            ensemble_size=ensemble,
            generator=torch.Generator().manual_seed(seeds[0]),
            chunk_size=cfg.pretrain.chunk_size,
            member_losses=member_losses,
            keep_best=cfg.pretrain.keep_best,
            converged=converged,
            validation=None if validation is None else validation.to(device),
            report=report,
            objective=cfg.pretrain.objective,
        )
    inflation = None
    # A filter whose dynamics have no learned diagonal noise (filter.dynamics=known) has none to widen.
    if cfg.pretrain.calibrate_inflation and dynamics_noises(particle_filter):
        if validation is None:
            raise ValueError(
                "pretrain.calibrate_inflation=true needs held-out trajectories: pretrain.profile=converged"
            )
        inflation = calibrate_inflation(
            particle_filter, validation.to(device), list(cfg.pretrain.inflation_factors), ensemble, seeds[0]
        )
    wall_time = time.perf_counter() - started
    return Pretrained(
        data, particle_filter, optimizer, losses, member_losses, report, wall_time, inflation=inflation
    )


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
    "online.grad_clip",
    "runtime.device",
)


_ABSENT = object()


def pretrain_config(cfg: Any) -> dict[str, Any]:
    """The entries of ``cfg`` that pre-training depends on, flattened to dotted names.

    >>> from omegaconf import OmegaConf
    >>> pretrain_config(OmegaConf.create({"seed": 0, "pretrain": {"epochs": 1}, "steps": 9}))
    {'pretrain.epochs': 1, 'seed': 0}
    >>> pretrain_config(OmegaConf.create({"online": {"grad_clip": 5.0, "window_length": 10}}))
    {'online.grad_clip': 5.0}
    """
    from omegaconf import OmegaConf

    flat: dict[str, Any] = {}

    def walk(name: str, value: Any) -> None:
        if not isinstance(value, dict):
            flat[name] = value
            return
        for key, inner in value.items():
            walk(f"{name}.{key}", inner)

    for key in PRETRAIN_CONFIG_KEYS:
        value = OmegaConf.select(cfg, key, default=_ABSENT)
        if value is not _ABSENT:
            walk(key, OmegaConf.to_container(value, resolve=True) if OmegaConf.is_config(value) else value)
    return dict(sorted(flat.items()))


def saved_pretraining(cfg: Any) -> Pretrained:
    """:func:`pretrained_filter`, saved once: with ``cfg.runtime.checkpoint_dir`` the pre-trained filter
    and optimiser are written to :data:`PRETRAINED_FILE` there, and a resume
    (``cfg.runtime.resume``) loads them instead of training again.

    Raises:
        oldpf_td.checkpoints.SetupMismatchError: the saved filter was pre-trained with
            another config (:func:`pretrain_config`) or has another structure; the message
            lists each differing entry.
    """
    folder = cfg.runtime.checkpoint_dir
    if folder is None:
        return pretrained_filter(cfg)
    path = Path(folder) / PRETRAINED_FILE
    if cfg.runtime.resume and path.exists():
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
    >>> from oldpf_td.experiments.registry import make_data
    >>> data = make_data(SimpleNamespace(name="lgssm", d=2, variant="code"), [0, 1], 30, 10, 5)
    >>> cfg = OmegaConf.create({"profile": "converged", "validation_fraction": 0.2})
    >>> options, train, validation = converged_profile(cfg, data)
    >>> train.batch_size, validation.batch_size
    (torch.Size([16, 5]), torch.Size([4, 5]))
    """
    profile = pretrain_cfg.profile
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
