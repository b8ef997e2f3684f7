"""The tasks' data: each seed's simulated pre-training trajectories and online stream.

:func:`experiment_data` reads a run config; :func:`make_data` takes the experiment section
directly. The tasks (``tracking``, ``lgssm``) are a registry, :data:`TASKS`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch
from tensordict import TensorDictBase
from torch import nn

from oldpf_td.data.lgssm import lgssm_params, simulate_lgssm
from oldpf_td.data.tracking import simulate_tracking, tracking_params
from oldpf_td.modules.maps import FixedAffine
from oldpf_td.modules.priors import UniformBoxPrior
from oldpf_td.modules.tracking_models import tracking_prior


@dataclass
class ExperimentData:
    """Pre-training trajectories and the online stream of one seed."""

    name: str
    variant: str
    pretrain: TensorDictBase
    stream: TensorDictBase
    prior: nn.Module
    num_seeds: int = 1
    #: The task's model parameters by stage (``pretrain``, ``online``), as simulated.
    params: dict[str, Any] = field(default_factory=dict)

    @property
    def ensemble_size(self) -> int | None:
        """``E`` for several seeds (one filter each, in one pass), ``None`` for one."""
        return self.num_seeds if self.num_seeds > 1 else None


#: Which model simulates the pre-training trajectories: ``pretrain`` (the protocol) or
#: ``online`` (the online model itself: a control without distribution shift).
PRETRAIN_STAGES = ("pretrain", "online")


@dataclass(frozen=True)
class Task:
    """A task: how its data are simulated and where the filter's initial particles lie.

    Attributes:
        name: the ``experiment.name`` that selects it.
        params: ``params(experiment, stage) -> parameters`` of the model at ``stage``
            (``pretrain`` or ``online``) for the experiment config section.
        simulate: ``simulate(params, trajectories, length, generator=...) -> TensorDict``
            of batch ``[trajectories, length]`` with ``state`` and ``observation``.
        prior: ``prior(states) -> module`` with ``sample(B, N)``, from the pre-training states.
    """

    name: str
    params: Callable[[Any, str], Any]
    simulate: Callable[..., TensorDictBase]
    prior: Callable[[torch.Tensor], nn.Module]


#: The registered tasks by name (:func:`register_task`).
TASKS: dict[str, Task] = {}


def register_task(task: Task) -> Task:
    """Add ``task`` to :data:`TASKS` (refusing a name already taken).

    >>> sorted(TASKS)
    ['lgssm', 'tracking']
    """
    if task.name in TASKS:
        raise ValueError(f"task {task.name!r} is already registered")
    TASKS[task.name] = task
    return task


def get_task(name: str) -> Task:
    """The registered task ``name``, or an error listing the known ones."""
    if name not in TASKS:
        raise ValueError(f"unknown experiment {name!r}; known: {sorted(TASKS)}")
    return TASKS[name]


register_task(
    Task(
        "tracking",
        params=lambda experiment, stage: tracking_params(
            stage,
            experiment.variant,
            float(getattr(experiment, "pretrain_turn", 5.0)),
            float(getattr(experiment, "online_turn", -5.0)),
        ),
        simulate=simulate_tracking,
        prior=tracking_prior,
    )
)
register_task(
    Task(
        "lgssm",
        params=lambda experiment, stage: lgssm_params(experiment.d, stage, experiment.variant),
        simulate=simulate_lgssm,
        prior=UniformBoxPrior.from_states,
    )
)


def _simulate(
    experiment: Any, seed: int, steps: int, trajectories: int, length: int, pretrain_stage: str = "pretrain"
) -> tuple[TensorDictBase, TensorDictBase]:
    task = get_task(experiment.name)
    generator = torch.Generator().manual_seed(seed)
    pretrain = task.simulate(
        task.params(experiment, pretrain_stage), trajectories, length, generator=generator
    )
    online = task.simulate(task.params(experiment, "online"), 1, steps, generator=generator)
    return pretrain, online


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
    task = get_task(experiment.name)
    prior = task.prior(train.get("state"))
    params = {stage: task.params(experiment, stage) for stage in ("pretrain", "online")}
    return ExperimentData(experiment.name, experiment.variant, train, stream, prior, len(seeds), params)


def experiment_data(cfg: Any, seeds: int | Sequence[int]) -> ExperimentData:
    """:func:`make_data` for a run config: its experiment, steps and ``pretrain`` section
    (``pretrain.stage``: which model simulates the pre-training set)."""
    pretrain = cfg.pretrain
    return make_data(cfg.experiment, seeds, cfg.steps, pretrain.trajectories, pretrain.length, pretrain.stage)


def increment_scale(states: torch.Tensor, floor: float = 1e-3) -> torch.Tensor:
    """Per-dimension std of one-step state increments: the initial base scales (floored)."""
    increments = (states[:, 1:] - states[:, :-1]).reshape(-1, states.shape[-1])
    return increments.std(0).clamp_min(floor)


def standardiser(values: torch.Tensor) -> FixedAffine:
    """The fixed affine map that standardises ``values`` ``(..., d)`` per dimension."""
    flat = values.reshape(-1, values.shape[-1])
    return FixedAffine(flat.mean(0), flat.std(0).clamp_min(1e-6))
