"""The schema of the hydra configs in ``configs/``: one dataclass per node, stored in hydra's ConfigStore.

The YAML files name these schemas first in their defaults lists (``online_schema``,
``reproduce_schema``; in a group, e.g. ``optimizer/adamw_schema``), so a composed config is
typed: a misspelt key or a value of the wrong type fails at composition, with an omegaconf
error naming the key, and the code reads ``cfg.key`` with no fallback. Each default here is
the value the YAML gives (``tests/test_config_schema.py`` checks that they agree); a key the
YAML may leave out is ``Optional[...] = None``.

Importing this module registers the schemas (:func:`register_configs`, idempotent); the places
that compose configs import it: :mod:`oldpf_td.experiments.cli`,
:mod:`oldpf_td.experiments.reproduction`, the tests'
``conftest.py`` and the benchmarks and studies that call ``hydra.compose``.

>>> from omegaconf import OmegaConf
>>> cfg = OmegaConf.structured(FilterConfig)
>>> cfg.resampler, cfg.ess_threshold
('systematic', 1.0)
>>> cfg.num_blocks = "two"  # doctest: +ELLIPSIS
Traceback (most recent call last):
    ...
omegaconf.errors.ValidationError: Value 'two' of type 'str' could not be converted to Integer
    full_key: num_blocks
    ...
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, fields
from typing import Any

from omegaconf import MISSING, DictConfig, OmegaConf

__all__ = [
    "EXPERIMENT_SCHEMAS",
    "MOVED_KEYS",
    "AdamConfig",
    "AdamWConfig",
    "BaselinesConfig",
    "ConvergedPretrainConfig",
    "FilterConfig",
    "LabelsConfig",
    "LgssmExperimentConfig",
    "LoggerConfig",
    "OnlineConfig",
    "OnlineJobConfig",
    "PaperPretrainConfig",
    "ReferenceConfig",
    "ReplayConfig",
    "ReproduceConfig",
    "ReproduceReferenceConfig",
    "RuntimeConfig",
    "StudyConfig",
    "TrackingExperimentConfig",
    "refuse_moved_overrides",
    "register_configs",
    "typed_experiment",
]


# --- groups with one schema for every option ---------------------------------------------------


@dataclass
class FilterConfig:
    """``filter/``: the NF-DPF's parts (the comments of ``configs/filter/nf.yaml`` say what each does)."""

    hidden: list[int] = field(default_factory=lambda: [32])
    num_blocks: int = 2
    dynamics_linear_init: str = "identity"
    proposal: str = "flow"
    resampler: str = "systematic"
    ess_threshold: float = 1.0  # the paper's (every step), not the library's 0.5: the experiments' own
    soft_alpha: float | None = None
    ot_epsilon: float = 0.5
    ot_tolerance: float = 0.001
    ot_max_iterations: int = 100
    ot_scaling: str = "std"
    ot_gradient: str = "autograd"
    resampling_gradient: str = "values"
    score_baseline: str = "none"
    score_horizon: int | None = None
    backward_draws: int | None = None  # resampling_gradient=paris: K backward draws (None: the loss's 2)
    measurement: str = "flow"
    dynamics: str = "flow"
    noise_inflation: float = 100.0
    defensive_fraction: float | None = None
    jump: float = 0.01
    state_scaling: str = "data"
    compile_step: bool = False
    compile_unroll: int = 1


@dataclass
class LoggerConfig:
    """``logger/``: where the run's metrics go (``kind``: each option's own, no shared default)."""

    kind: str = MISSING
    project: str = "oldpf_td"


@dataclass
class ReferenceConfig:
    """One reference row of ``baselines.references``: a bootstrap filter with the true model."""

    particles: int = MISSING
    noise_inflation: float = MISSING


@dataclass
class BaselinesConfig:
    """``baselines/``: the rows printed beside the methods."""

    references: list[ReferenceConfig] = field(
        default_factory=lambda: [ReferenceConfig(100, 100.0), ReferenceConfig(10000, 10.0)]
    )


# --- groups with a schema per option ---------------------------------------------------------


@dataclass
class LgssmExperimentConfig:
    """``experiment/lgssm``: the multivariate linear Gaussian state-space model."""

    name: str = "lgssm"
    d: int = 2
    variant: str = "code"
    lr: float = 0.002


@dataclass
class TrackingExperimentConfig:
    """``experiment/tracking``: maneuvering-target tracking (no dimension: the state is fixed)."""

    name: str = "tracking"
    variant: str = "code"
    lr: float = 0.005
    pretrain_turn: float = 5.0
    online_turn: float = -5.0


@dataclass
class AdamConfig:
    """``optimizer/adam``; ``lr`` is ``${experiment.lr}`` in the YAML."""

    name: str = "adam"
    lr: float = MISSING
    fused: bool = False


@dataclass
class AdamWConfig(AdamConfig):
    """``optimizer/adamw``: Adam with decoupled weight decay."""

    name: str = "adamw"
    weight_decay: float = 0.01


@dataclass
class PaperPretrainConfig:
    """``pretrain/paper``: the published pre-training protocol."""

    profile: str = "paper"
    trajectories: int = 500
    length: int = 50
    epochs: int = 1
    batch_size: int = 10
    keep_best: bool = False
    stage: str = "pretrain"
    learn: list[str] | None = None
    chunk_size: int | None = None
    objective: str = "filter"
    calibrate_inflation: bool = False
    inflation_factors: list[float] = field(default_factory=lambda: [1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0])


@dataclass
class ConvergedPretrainConfig(PaperPretrainConfig):
    """``pretrain/converged``: validation, a cosine schedule, clipping and a guard
    (:class:`~oldpf_td.offline_profile.ConvergedOptions` reads these keys)."""

    profile: str = "converged"
    objective: str = "likelihood"
    epochs: int = 20
    validation_fraction: float = 0.1
    validate_every: int = 20
    min_lr_ratio: float = 0.05
    clip_factor: float | None = 3.0
    guard_factor: float | None = 4.0
    calibrate_inflation: bool = True


# --- the keys of the `@package _global_` groups online/, study/ and runtime/ --------------------


@dataclass
class LabelsConfig:
    """``online.labels``: which steps of the stream carry their true state (method ``semi``), and how
    a label scores."""

    every: int | None = None
    fraction: float | None = None
    burst: list[int] | None = None
    weight: float = 1.0
    scale: str = "per_coordinate"
    score: str = "gaussian"
    assimilate: bool = False


@dataclass
class ReplayConfig:
    """``study.replay``: rehearsal of the labelled pre-training set online (:mod:`oldpf_td.addons.replay`)."""

    weight: float = 0.0
    batch_size: int = 1
    length: int | None = None


@dataclass
class GateConfig:
    """``online.gate``: the evidence gate of online learning (:mod:`oldpf_td.addons.gate`)."""

    enabled: bool = False
    threshold: float = 3.0
    discount: float = 0.95
    min_windows: float = 5.0
    shrink: float = 0.5
    grow: float = 2.0


@dataclass
class WidthSearchConfig:
    """``online.width_search``: the online choice of the dynamics noise's width
    (:class:`~oldpf_td.addons.inflation.WidthSearch`)."""

    enabled: bool = False
    steps: list[float] = field(default_factory=lambda: [0.5, 2.0])
    every: int = 50
    history: int = 25


@dataclass
class OnlineConfig:
    """``online`` (``configs/online/``): how the online methods learn, window by window."""

    window_length: int = 10
    steps_per_window: int = 1
    grad_clip: float | None = None
    lr: float | None = None  # None: the pre-training learning rate, as in the paper
    beta2: float | None = None  # Adam's second-moment decay online (None: the pre-training one)
    reset_optimizer: bool = False
    learn: list[str] = field(default_factory=lambda: ["dynamics", "proposal", "measurement"])
    oracle_learn: list[str] | None = None
    gate: GateConfig = field(default_factory=GateConfig)
    width_search: WidthSearchConfig = field(default_factory=WidthSearchConfig)
    labels: LabelsConfig = field(default_factory=LabelsConfig)


@dataclass
class StudyConfig:
    """``study`` (``configs/study/``): the research switches, all off by default."""

    anchor_rate: float = 0.0
    replay: ReplayConfig = field(default_factory=ReplayConfig)
    obs_norm: bool = False
    turn_starts: list[float] = field(default_factory=lambda: [-7.5, -2.5, 2.5, 7.5])
    start_forget: float = 0.9


@dataclass
class RuntimeConfig:
    """``runtime`` (``configs/runtime/``): where and how a run executes."""

    device: str = "cpu"
    threads: int = 1
    flush_denormal: bool = True
    network_kernels: str = "reference"
    progress: bool = True
    draw_seed: int | None = None
    record_nonfinite: bool = False
    checkpoint_dir: str | None = None
    checkpoint_every: int = 50
    resume: bool = False


#: The keys renamed when they moved into a group, by their old top-level names.
_RENAMED_KEYS = {
    "online_lr": "online.lr",
    "online_beta2": "online.beta2",
    "online_learn": "online.learn",
    "online_obs_norm": "study.obs_norm",
}
#: The top-level keys that moved into a group (every key of ``online``, ``study`` and
#: ``runtime`` was one), and their names there (``online.window_length``); an override of the
#: old name is refused naming the new one (:func:`refuse_moved_overrides`).
MOVED_KEYS: dict[str, str] = {
    **{
        item.name: f"{group}.{item.name}"
        for group, node in (("online", OnlineConfig), ("study", StudyConfig), ("runtime", RuntimeConfig))
        for item in fields(node)
        if f"{group}.{item.name}" not in _RENAMED_KEYS.values()
    },
    **_RENAMED_KEYS,
}


def refuse_moved_overrides(overrides: Sequence[str]) -> None:
    """Refuse a command-line override of a key that moved into a group, naming its new key.

    >>> refuse_moved_overrides(["seed=3", "online.window_length=20"])
    >>> refuse_moved_overrides(["window_length=20"])
    Traceback (most recent call last):
        ...
    ValueError: window_length=20: the key moved to online.window_length; write online.window_length=20
    """
    for override in overrides:
        name, equals, value = override.lstrip("+~").partition("=")
        first = name.split(".")[0]
        if equals and first in MOVED_KEYS:
            new = MOVED_KEYS[first] + name[len(first) :]
            raise ValueError(f"{override}: the key moved to {new}; write {new}={value}")


@dataclass
class _RunKeys:
    """The keys every run config has: the groups ``online``, ``study`` and ``runtime``, and the
    seeds, stream and filter size."""

    online: OnlineConfig = field(default_factory=OnlineConfig)
    study: StudyConfig = field(default_factory=StudyConfig)
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)
    # the primary config
    seed: int = 0
    seeds: list[int] | None = None
    steps: int = 5000
    methods: list[str] = field(default_factory=lambda: ["pretrained", "ol_dpf", "oracle"])
    num_particles: int = 100
    # the groups
    filter: FilterConfig = field(default_factory=FilterConfig)
    optimizer: Any = MISSING  # AdamConfig | AdamWConfig, typed by the option's own schema
    pretrain: Any = MISSING  # PaperPretrainConfig | ConvergedPretrainConfig, likewise
    logger: LoggerConfig = field(default_factory=LoggerConfig)


# --- the primary configs -----------------------------------------------------------------------


@dataclass
class OnlineJobConfig(_RunKeys):
    """``online_tracking`` and ``online_lgssm``: pre-train, then run the methods online."""

    # LgssmExperimentConfig | TrackingExperimentConfig, typed by the option, or the section of a
    # task registered from outside (oldpf_td.experiments.registry.register_task) with its own option in the
    # ConfigStore; `name` is any registered task's, checked against the registry when the data are
    # made (the schema lists no task: a task registered at run time runs from a config)
    experiment: Any = MISSING
    baselines: BaselinesConfig = field(default_factory=BaselinesConfig)


@dataclass
class ReproduceReferenceConfig:
    """``reference`` of ``reproduce``: the tracking reference filter."""

    particles: int = 10000
    # one factor, or one per variant ({code: 10.0, paper: 1.0}); omegaconf has no union type
    noise_inflation: Any = field(default_factory=lambda: {"code": 10.0, "paper": 1.0})


@dataclass
class ReproduceConfig(_RunKeys):
    """``reproduce`` (``benchmarks/reproduce.py``): the paper's tables for many seeds; the
    experiment of each setting is filled in by :func:`~oldpf_td.experiments.reproduction.setting_config`."""

    variant: str = "code"
    settings: list[str] = field(default_factory=lambda: ["lgssm2", "lgssm5", "lgssm10", "tracking"])
    num_seeds: int = 50
    first_seed: int = 0
    setting: str | None = None  # one setting alone: a job of the -m sweep over `settings`
    workers: int = 2  # -m on one machine: jobs at once (the joblib launcher's n_jobs)
    reference: ReproduceReferenceConfig = field(default_factory=ReproduceReferenceConfig)
    experiment: dict[str, Any] = field(default_factory=dict)


#: The schema of each built-in task's ``experiment`` section, by task name.
EXPERIMENT_SCHEMAS: dict[str, type] = {"lgssm": LgssmExperimentConfig, "tracking": TrackingExperimentConfig}


def typed_experiment(section: Any) -> DictConfig:
    """An ``experiment`` section built outside a YAML file, through its task's schema: every key
    typed and the missing ones at their defaults (a task registered from outside: as given).

    >>> section = typed_experiment({"name": "tracking", "variant": "paper"})
    >>> section.variant, section.pretrain_turn, section.online_turn
    ('paper', 5.0, -5.0)
    >>> typed_experiment({"name": "tracking", "pretrain_turn": "fast"})  # doctest: +ELLIPSIS
    Traceback (most recent call last):
        ...
    omegaconf.errors.ValidationError: Value 'fast' of type 'str' could not be converted to Float...
    """
    schema = EXPERIMENT_SCHEMAS.get(section["name"])
    if schema is None:
        return OmegaConf.create(dict(section))
    return OmegaConf.merge(OmegaConf.structured(schema), dict(section))


#: (group, name, node) of every schema in the ConfigStore; the YAML files name them in their defaults.
SCHEMAS: tuple[tuple[str | None, str, type], ...] = (
    (None, "online_schema", OnlineJobConfig),
    (None, "reproduce_schema", ReproduceConfig),
    ("experiment", "lgssm_schema", LgssmExperimentConfig),
    ("experiment", "tracking_schema", TrackingExperimentConfig),
    ("optimizer", "adam_schema", AdamConfig),
    ("optimizer", "adamw_schema", AdamWConfig),
    ("pretrain", "paper_schema", PaperPretrainConfig),
    ("pretrain", "converged_schema", ConvergedPretrainConfig),
)


def register_configs() -> None:
    """Store every schema of :data:`SCHEMAS` in hydra's ConfigStore (again: the same entries)."""
    from hydra.core.config_store import ConfigStore

    store = ConfigStore.instance()
    for group, name, node in SCHEMAS:
        store.store(group=group, name=name, node=node)


register_configs()
