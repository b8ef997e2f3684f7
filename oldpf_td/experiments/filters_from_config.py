"""The experiments' filters, built from a ``filter`` config, and which of their components learn."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Sequence
from typing import Any

import torch
from torch import nn

from oldpf_td.experiments.task_types import ExperimentData
from oldpf_td.modules.filter import ParticleFilter
from oldpf_td.modules.maps import FixedAffine
from oldpf_td.modules.resampling import TRANSPORT_SCHEMES, Resampler, independent_schemes


def increment_scale(states: torch.Tensor, floor: float = 1e-3) -> torch.Tensor:
    """Per-dimension std of one-step state increments: the initial base scales (floored)."""
    increments = (states[:, 1:] - states[:, :-1]).reshape(-1, states.shape[-1])
    return increments.std(0).clamp_min(floor)


def standardiser(values: torch.Tensor) -> FixedAffine:
    """The fixed affine map that standardises ``values`` ``(..., d)`` per dimension."""
    flat = values.reshape(-1, values.shape[-1])
    return FixedAffine(flat.mean(0), flat.std(0).clamp_min(1e-6))


def resampling_gradient(filter_cfg: Any) -> str:
    """The filter config's ``resampling_gradient``; ``score``
    needs a resampler with independent ancestor draws."""
    gradient = filter_cfg.resampling_gradient
    if gradient != "values" and filter_cfg.resampler in TRANSPORT_SCHEMES:
        raise ValueError(
            f"filter.resampling_gradient={gradient} needs ancestor indices; filter.resampler="
            f"{filter_cfg.resampler} transports the cloud (use resampling_gradient=values)"
        )
    if gradient == "score" and filter_cfg.resampler not in independent_schemes():
        raise ValueError(
            f"filter.resampling_gradient=score needs filter.resampler in {independent_schemes()} "
            f"(independent ancestor draws), got {filter_cfg.resampler!r}"
        )
    return gradient


def elbo_options(filter_cfg: Any) -> dict[str, Any]:
    """The :class:`~oldpf_td.objectives.OnlineELBOLoss` options of a filter config.

    >>> from oldpf_td.experiments.config_schema import FilterConfig
    >>> cfg = FilterConfig(resampler="multinomial", resampling_gradient="score", score_horizon=3)
    >>> elbo_options(cfg)
    {'resampling_gradient': 'score', 'score_baseline': 'none', 'score_horizon': 3}
    >>> elbo_options(FilterConfig(resampling_gradient="paris", backward_draws=4))["backward_draws"]
    4
    """
    options = {
        "resampling_gradient": resampling_gradient(filter_cfg),
        "score_baseline": filter_cfg.score_baseline,
        "score_horizon": filter_cfg.score_horizon,
    }
    draws = filter_cfg.backward_draws
    if draws is not None:  # an option of resampling_gradient=paris, refused by the loss otherwise
        options["backward_draws"] = draws
    return options


def transport_options(filter_cfg: Any) -> dict[str, Any]:
    """The ``ot_*`` options of a filter config as :class:`~oldpf_td.modules.resampling.Resampler`
    arguments, for a transport resampler (``filter.resampler=ot``); none for the others.

    >>> from oldpf_td.experiments.config_schema import FilterConfig
    >>> transport_options(FilterConfig(resampler="ot", ot_epsilon=0.5))["epsilon"]
    0.5
    >>> transport_options(FilterConfig())
    {}
    """
    if filter_cfg.resampler not in TRANSPORT_SCHEMES:
        return {}
    return {
        "epsilon": float(filter_cfg.ot_epsilon),
        "tolerance": float(filter_cfg.ot_tolerance),
        "max_iterations": int(filter_cfg.ot_max_iterations),
        "scaling": filter_cfg.ot_scaling,
        "ot_gradient": filter_cfg.ot_gradient,
    }


PROPOSALS = ("flow", "bootstrap", "linearised")
LINEAR_INITS = ("identity", "zero")


def dynamics_linear_weight(filter_cfg: Any, state_dim: int) -> torch.Tensor | None:
    """``filter.dynamics_linear_init``: the generic dynamics' mean network's starting linear part.

    ``identity`` (the default, ``None`` here) or ``zero``. With ``zero`` the mean starts at the
    state normaliser's shift; far outside the training states, where the MLP's tanh units
    saturate, a linear part that stays small pulls a state back, where one left near the
    identity barely does (``docs/online-learning-diagnosis.md``). Only the generic dynamics
    have this part: with ``filter.dynamics=known`` anything but ``identity`` is an error.

    >>> from oldpf_td.experiments.config_schema import FilterConfig
    >>> dynamics_linear_weight(FilterConfig(), 2) is None
    True
    >>> dynamics_linear_weight(FilterConfig(dynamics_linear_init="zero"), 2).tolist()
    [[0.0, 0.0], [0.0, 0.0]]
    """
    kind = filter_cfg.dynamics_linear_init
    if kind not in LINEAR_INITS:
        raise ValueError(f"filter.dynamics_linear_init must be one of {list(LINEAR_INITS)}, got {kind!r}")
    if kind == "identity":
        return None
    if filter_cfg.dynamics != "flow":
        raise ValueError(
            "filter.dynamics_linear_init applies to the generic dynamics (dynamics=flow); with "
            f"dynamics={filter_cfg.dynamics} use identity"
        )
    return torch.zeros(state_dim, state_dim)


def proposal_kind(filter_cfg: Any) -> str:
    """``filter.proposal``: ``flow`` (the learned conditional flow, the default), ``bootstrap``, or
    ``linearised`` (tracking, with ``filter.dynamics=turn_state``: one extended-Kalman update a
    particle).

    >>> from oldpf_td.experiments.config_schema import FilterConfig
    >>> proposal_kind(FilterConfig()), proposal_kind(FilterConfig(proposal="bootstrap"))
    ('flow', 'bootstrap')
    """
    kind = filter_cfg.proposal
    if kind not in PROPOSALS:
        raise ValueError(f"filter.proposal must be one of {list(PROPOSALS)}, got {kind!r}")
    return kind


def make_filter(data: ExperimentData, filter_cfg: Any, num_particles: int) -> ParticleFilter:
    """The NF-DPF of an experiment; ``filter_cfg.measurement == "known"`` injects the
    true measurement form (sensor position and gain learned) on the tracking task, and with
    ``filter_cfg.dynamics == "known"`` the true dynamic form too (tracking: the turn learned;
    LGSSM: the linear Gaussian form, ``A`` and ``C`` learned). ``filter_cfg.proposal ==
    "bootstrap"`` proposes from the dynamics instead of a learned proposal.

    The task's own builder (:attr:`~oldpf_td.experiments.task_types.Task.filter_builder`, read from
    ``data.task``) builds the filter from the settings common to the NF-DPFs."""
    states = data.pretrain.get("state")
    dx = states.shape[-1]
    scale = increment_scale(states)
    common = dict(
        num_particles=num_particles,
        hidden=tuple(filter_cfg.hidden),
        num_blocks=filter_cfg.num_blocks,
        dynamics_scale=scale,
        proposal_scale=scale,
        resampler=Resampler(
            filter_cfg.resampler,
            ess_threshold=filter_cfg.ess_threshold,
            soft_alpha=filter_cfg.soft_alpha,
            record_ancestor_log_prob=resampling_gradient(filter_cfg) == "score",
            **transport_options(filter_cfg),
        ),
        ensemble_size=data.ensemble_size,
        bootstrap=proposal_kind(filter_cfg) == "bootstrap",
        dynamics_linear_weight=dynamics_linear_weight(filter_cfg, dx),
    )
    particle_filter = data.task.filter_builder(data, filter_cfg, num_particles, common)
    particle_filter.compile_step = bool(filter_cfg.compile_step)
    particle_filter.compile_unroll = filter_cfg.compile_unroll
    return particle_filter


def check_dynamics(filter_cfg: Any, known: Sequence[str], task: str) -> None:
    if filter_cfg.dynamics not in known:
        kind = filter_cfg.dynamics
        raise ValueError(f"filter.dynamics must be one of {list(known)} on {task}, got {kind!r}")


#: The learned components of a filter built by :func:`make_filter`, by name.
COMPONENTS = {
    "dynamics": ("propose", "dynamics"),
    "proposal": ("propose", "proposal"),
    "measurement": ("likelihood", "measurement"),
}


def learned_components(cfg: Any, method: str) -> list[str]:
    """The components ``method`` updates online (see :data:`COMPONENTS`).

    ``online.learn`` (``configs/online/default.yaml``: all three) for every learning method; for
    the supervised ``oracle``, ``online.oracle_learn`` instead when it is set. Labels pin the
    state's coordinates, so the oracle can learn components that the ELBO alone would let drift.

    >>> from omegaconf import OmegaConf
    >>> cfg = OmegaConf.create({"online": {"learn": ["measurement"], "oracle_learn": None}})
    >>> learned_components(cfg, "ol_dpf"), learned_components(cfg, "oracle")
    (['measurement'], ['measurement'])
    >>> cfg.online.oracle_learn = ["dynamics", "measurement"]
    >>> learned_components(cfg, "ol_dpf"), learned_components(cfg, "oracle")
    (['measurement'], ['dynamics', 'measurement'])
    """
    learn = cfg.online.learn
    if method == "oracle" and cfg.online.oracle_learn is not None:
        learn = cfg.online.oracle_learn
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
