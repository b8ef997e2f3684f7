"""The particle filter: a step as a ``TensorDictSequential``, and a window runner.

:func:`build_filter` composes propose, (transition density), likelihood,
weigh, estimate and resample modules into one step. :class:`ParticleFilter`
runs that step over a window TensorDict of batch ``[B, L]`` and writes the
per-step outputs (batch ``[B, L]``) and the particle state after each step into
it (or returns the outputs and the final particle state, batch ``[B, N]``, from
:meth:`ParticleFilter.filter`). Within a window every quantity keeps its autograd graph; the
caller decides whether to detach the particles it carries to the next window.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, fields, replace
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential, skip_existing
from torch import nn

from oldpf_td.checks import check_integer, check_output, require_method
from oldpf_td.data.labels import labelled_rows
from oldpf_td.modules.components import Estimate, Likelihood, Propose, TransitionDensity, Weigh
from oldpf_td.modules.fused_step import FusedStep, Labels, fuse
from oldpf_td.modules.gradients import CLOUD_KEEPING_MODES, current_mode, detaches_values
from oldpf_td.modules.particle_state import PARTICLES_KEY, next_key, particles_at, with_particles
from oldpf_td.modules.resampling import ANCESTOR_LOG_PROB_KEY, DEFAULT_ESS_THRESHOLD, Resampler
from oldpf_td.modules.tensordict_shortcuts import new_particles, set_computed

NestedKey = str | tuple[str, ...]

__all__ = [
    "OPTIONAL_STEP_OUTPUT_KEYS",
    "STEP_OUTPUT_KEYS",
    "FilterKeys",
    "FilterStep",
    "GenericStepWarning",
    "ParticleFilter",
    "build_filter",
    "drawing_from",
]

STEP_OUTPUT_KEYS = ("estimate", "ess", "log_evidence", "resampled", "degenerate")
#: Per-step outputs collected when the step writes them (a resampler recording its
#: ancestors' log-probability).
OPTIONAL_STEP_OUTPUT_KEYS = (ANCESTOR_LOG_PROB_KEY,)
#: Steps of per-step outputs the fused step's no-gradient record holds before copying them into
#: the window's tensors (``_StepOutputs``' ``buffer_steps``).
_FUSED_BUFFER_STEPS = 64


def split_missing(
    observation: torch.Tensor, key: str = "observation"
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Separate missing measurements (all-NaN rows over the last dimension) from the data.

    Returns the observations with missing rows zero-filled and the boolean ``observed``
    mask (shape ``observation.shape[:-1]``), or the observations and ``None`` when nothing
    is missing. A row that is only partly NaN raises a ``ValueError`` giving its index.

    >>> y, observed = split_missing(torch.tensor([[1.0, 2.0], [float("nan"), float("nan")]]))
    >>> y.tolist(), observed.tolist()
    ([[1.0, 2.0], [0.0, 0.0]], [True, False])
    """
    missing = torch.isnan(observation)
    if not bool(missing.any()):
        return observation, None
    row_missing = missing.all(-1)
    partial = missing.any(-1) & ~row_missing
    if bool(partial.any()):
        where = tuple(partial.nonzero()[0].tolist())
        names = ", ".join("bt"[: partial.dim()]) if partial.dim() <= 2 else "index"
        raise ValueError(
            f"{key!r}: partly NaN observation at ({names}) = {where}; "
            "a missing measurement must be NaN in every component"
        )
    return observation.masked_fill(missing, 0.0), ~row_missing


def build_filter(
    *,
    dynamics: nn.Module,
    measurement: nn.Module,
    prior: nn.Module,
    num_particles: int,
    proposal: nn.Module | None = None,
    resampler: Resampler | str = "systematic",
    ess_threshold: float = DEFAULT_ESS_THRESHOLD,
    outputs: Sequence[str] | None = None,
    fused: bool | None = None,
    compile_step: bool = False,
    compile_unroll: int = 1,
) -> ParticleFilter:
    """Compose a particle filter from its models.

    Args:
        dynamics: ``sample(x_prev)`` and (unless bootstrap) ``log_prob(x, x_prev)``
            (``docs/model-protocol.md``); ``d_x`` is its ``state_dim`` or the prior's.
        measurement: ``log_prob(y, x)``, with ``obs_dim``.
        prior: ``sample(B, N)`` for the initial particles.
        num_particles: ``N >= 1``.
        proposal: ``sample(x_prev, y) -> (x, log_q)``; ``None`` is the bootstrap filter.
        resampler: a :class:`Resampler` or a scheme name.
        ess_threshold: used when ``resampler`` is a name: resample a row once its ESS falls
            below ``ess_threshold * N`` (``1.0``: every step, as the paper's experiments do in
            their config; ``0``: never). The default ``0.5`` is the standard adaptive choice,
            the :class:`Resampler`'s (see there for why).
        outputs: the per-step outputs to record (see :class:`ParticleFilter`); without
            ``estimate`` the step does not compute it. The losses need the default (all).
        fused: run the step fused (see :class:`ParticleFilter`).
        compile_step: run the fused step through ``torch.compile`` (see :class:`ParticleFilter`).
        compile_unroll: steps per compiled call (see :class:`ParticleFilter`).

    Raises:
        TypeError: a proposal with dynamics that have no ``log_prob`` (the weights need the
            transition density), naming the dynamics.
        ValueError: a dimension neither the dynamics nor the prior states.

    A model's outputs are checked at the filter's boundary when it runs: a shape other than
    the protocol's (``docs/model-protocol.md``) raises a ``ValueError`` naming the model.

    >>> from oldpf_td.modules.linear_gaussian import random_walk_dynamics, identity_measurement
    >>> from oldpf_td.modules.priors import GaussianPrior
    >>> pf = build_filter(dynamics=random_walk_dynamics(2), measurement=identity_measurement(2),
    ...                   prior=GaussianPrior(torch.zeros(2), torch.eye(2)), num_particles=50)
    >>> window = TensorDict({"observation": torch.randn(3, 7, 2)}, [3, 7])
    >>> outputs, particles = pf.filter(window)
    >>> outputs["estimate"].shape, particles.batch_size
    (torch.Size([3, 7, 2]), torch.Size([3, 50]))
    """
    if isinstance(resampler, str):
        resampler = Resampler(resampler, ess_threshold=ess_threshold)
    bootstrap = proposal is None
    if not bootstrap:
        require_method(dynamics, "log_prob", "dynamics", "a filter with a proposal (its transition density)")
    modules: dict[str, TensorDictModuleBase] = {"propose": Propose(proposal, dynamics)}
    if not bootstrap:
        modules["transition"] = TransitionDensity(dynamics)
    modules["likelihood"] = Likelihood(measurement)
    modules["weigh"] = Weigh(bootstrap)
    if outputs is None or "estimate" in outputs:
        modules["estimate"] = Estimate()
    modules["resample"] = resampler
    step = FilterStep(modules)
    state_dim = _given_or_stated(None, [dynamics, prior], "state_dim", "the dynamics or the prior")
    return ParticleFilter(
        step,
        prior,
        num_particles,
        state_dim,
        outputs=outputs,
        fused=fused,
        compile_step=compile_step,
        compile_unroll=compile_unroll,
    )


@dataclass(frozen=True)
class FilterKeys:
    """The keys :meth:`ParticleFilter.forward` reads (``observation``, and ``particles`` at the
    root) and writes (the per-step outputs; ``particles`` under ``"next"``), renamed by
    :meth:`ParticleFilter.set_keys`, as a torchrl ``LossModule``'s ``tensor_keys`` are."""

    observation: NestedKey = "observation"
    particles: NestedKey = PARTICLES_KEY
    estimate: NestedKey = "estimate"
    ess: NestedKey = "ess"
    log_evidence: NestedKey = "log_evidence"
    resampled: NestedKey = "resampled"
    degenerate: NestedKey = "degenerate"
    ancestor_log_prob: NestedKey = ANCESTOR_LOG_PROB_KEY


class GenericStepWarning(UserWarning):
    """A filter whose step cannot run fused runs the generic step (once per filter and reason)."""


class FilterStep(TensorDictSequential):
    """The filter step: a ``TensorDictSequential`` with a lean plain call.

    Called as ``step(root)`` in the default configuration (no ``tensordict_out``,
    keyword inputs, selected out-keys, in-place mode, partial tolerance or
    ``skip_existing``), it runs its modules in order on ``root`` itself, as
    ``TensorDictSequential`` does, without the generic dispatch around them (a
    few tens of microseconds a step). Every other call goes through
    ``TensorDictSequential.forward``.
    """

    #: Its calls are ``TensorDictSequential``'s, so the fused step may stand for it.
    calls_as_sequential = True

    def forward(self, tensordict: TensorDictBase = None, *args, **kwargs) -> TensorDictBase:
        if (
            args
            or kwargs
            or not isinstance(tensordict, TensorDictBase)
            or self.inplace is not None
            or self.partial_tolerant
            or self._select_before_return
            or skip_existing()
        ):
            if tensordict is None:
                return super().forward(*args, **kwargs)
            return super().forward(tensordict, *args, **kwargs)
        modules = self.module
        for name, module in modules.items() if isinstance(modules, nn.ModuleDict) else enumerate(modules):
            try:
                tensordict = module(tensordict)
            except Exception as error:
                if hasattr(error, "add_note"):
                    error.add_note(f"Failed while executing module '{name}'.")
                raise
        return tensordict


class _StepOutputs:
    """The per-step outputs of one window, gathered into ``(B, L, ...)`` tensors.

    With a gradient, each step's outputs are kept and stacked at the end (they hold the
    graph anyway). Without one (``torch.no_grad``), they are copied into tensors allocated
    at the first step, so a long window keeps ``L`` rows of numbers rather than ``L`` small
    tensors a key, whose allocator and object overhead came to 4-6 KiB a step
    (``docs/reliability.md``, one filter call over a long stream). With ``buffer_steps > 1``
    those copies are made ``buffer_steps`` rows at a time (one ``stack`` and one copy a key per
    block instead of a copy a key per step: at one stream a copy costs about as much as an
    arithmetic operation of the step), the block's rows held until then; the recorded values
    are the same. Only for a step whose outputs are new tensors each step (the fused step's):
    a step that updated an output in place would see its earlier rows change before the copy.
    """

    def __init__(
        self,
        length: int,
        preallocate: bool,
        keys: Sequence[str] | None = None,
        buffer_steps: int = 1,
        every_key: bool = False,
    ) -> None:
        self.length, self.preallocate, self.keys, self.every_key = length, preallocate, keys, every_key
        self.buffer_steps = buffer_steps if preallocate else 1
        self.values: dict[str, Any] = {}  # a (B, L, ...) tensor, or a list of (B, ...) ones
        self.pending: dict[str, list[torch.Tensor]] = {}  # the block's rows not yet copied
        self.pending_from = 0  # the step of the block's first row

    def record(self, t: int, root: TensorDictBase | Mapping[str, torch.Tensor]) -> None:
        """Keep step ``t``'s outputs, read from the root TensorDict (or a mapping of them)."""
        if t == 0:
            keys = self.keys
            if self.every_key:
                nested = isinstance(root, TensorDictBase)
                keys = list(root.keys(include_nested=True, leaves_only=True) if nested else root)
            elif keys is None:
                keys = [*STEP_OUTPUT_KEYS, *(k for k in OPTIONAL_STEP_OUTPUT_KEYS if k in root.keys())]
            for key in keys:
                value = root.get(key)
                shape = (value.shape[0], self.length, *value.shape[1:])
                self.values[key] = value.new_empty(shape) if self.preallocate else []
            self.pending = {key: [] for key in self.values}
        if self.buffer_steps > 1:
            for key, rows in self.pending.items():
                rows.append(root.get(key))
            if t + 1 - self.pending_from == self.buffer_steps:
                self._copy_pending()
            return
        for key, kept in self.values.items():
            if self.preallocate:
                kept[:, t] = root.get(key)
            else:
                kept.append(root.get(key))

    def _copy_pending(self) -> None:
        """Copy the block's held rows into the preallocated tensors."""
        held = 0
        for key, rows in self.pending.items():
            held = len(rows)
            if held:
                self.values[key][:, self.pending_from : self.pending_from + held] = torch.stack(rows, 1)
                rows.clear()
        self.pending_from += held

    def tensordict(self, batch: int, device: torch.device | None) -> TensorDict:
        if self.buffer_steps > 1:
            self._copy_pending()
        stacked = {k: v if self.preallocate else torch.stack(v, 1) for k, v in self.values.items()}
        if not self.every_key:
            return TensorDict(stacked, batch_size=[batch, self.length], device=device)
        gathered = TensorDict(batch_size=[batch, self.length], device=device)
        for key, value in stacked.items():  # nested keys too (a recursive score's entries)
            gathered.set(key, value)
        return gathered


@contextmanager
def drawing_from(generator: torch.Generator | None) -> Iterator[None]:
    """Make the random draws inside the block come from ``generator``'s stream.

    The library's modules draw with torch's default generator (``torch.randn``,
    ``torch.rand``), so a model written to the protocol needs no generator argument of
    its own. Inside this block the default generator of ``generator``'s device holds
    ``generator``'s state; on exit ``generator`` takes the advanced state and the default
    generator gets its own state back. ``None`` leaves the default generator in use.
    The default generator is process-wide: threads that draw at the same time share it.

    Args:
        generator: a CPU or CUDA ``torch.Generator``, or ``None``.

    >>> g = torch.Generator().manual_seed(0)
    >>> with drawing_from(g):
    ...     a = torch.rand(2)
    >>> torch.equal(a, torch.rand(2, generator=torch.Generator().manual_seed(0)))
    True
    """
    if generator is None:
        yield
        return
    device = generator.device
    if device.type not in ("cpu", "cuda"):
        raise ValueError(f"generator: expected a CPU or CUDA generator, got one on {device}")
    cuda = device.type == "cuda"
    with torch.random.fork_rng(devices=[device] if cuda else [], device_type="cuda"):
        if cuda:
            torch.cuda.set_rng_state(generator.get_state(), device)
        else:
            torch.set_rng_state(generator.get_state())
        try:
            yield
        finally:
            generator.set_state(torch.cuda.get_rng_state(device) if cuda else torch.get_rng_state())


def _condition_on_labels(root: TensorDictBase, labels: Labels, t: int) -> None:
    """Condition the root's cloud on step ``t``'s labels (:meth:`Labels.condition`)."""
    if not labels.any_at[t]:
        return
    particles = root.get("particles").clone(recurse=False)
    x, log_weight = labels.condition(particles.get("x"), particles.get("log_weight"), t)
    particles.set("x", x)
    particles.set("log_weight", log_weight)
    root.set("particles", particles)


def _cloud_recorder(clouds: _StepOutputs) -> Callable[[int, torch.Tensor, torch.Tensor], None]:
    """A fused step's cloud callback that keeps each step's cloud in ``clouds``."""
    return lambda t, x, log_weight: clouds.record(t, {"x": x, "log_weight": log_weight})


def _given_or_stated(value: int | None, parts: list, name: str, where: str) -> int:
    """``value``, or the ``name`` attribute its parts state (the first that does)."""
    if value is not None:
        check_integer(name, value, 1)
        return value
    for part in parts:
        stated = getattr(part, name, None)
        if stated is not None:
            return int(stated)
    raise ValueError(f"{name}: not given, and {where} has no {name!r} attribute to infer it from")


class ParticleFilter(TensorDictModuleBase):
    """Run a filter step over windows of observations.

    A TensorDict module: ``pf(window)`` reads the window's observations and the cloud it starts
    from (``"particles"``, the keyed state of :mod:`~oldpf_td.modules.particle_state`), and
    writes the per-step outputs and the cloud after each step (``("next", "particles")``) into
    it, so it composes into a ``TensorDictSequential``; :meth:`set_keys` renames the keys.
    :meth:`filter` is the same run returning ``(outputs, particles)``.

    Args:
        step: the filter step, a ``TensorDictSequential`` (see :func:`build_filter`).
        prior: initial distribution with ``sample(B, N)``.
        num_particles: ``N >= 1``.
        state_dim: ``d_x`` (``None``: the prior's ``state_dim``).
        obs_dim: ``d_y`` (``None``: the ``obs_dim`` of the step's measurement model, the model
            inside its :class:`~oldpf_td.modules.components.Likelihood`).
        observation_key: the window's observation key.
        outputs: the per-step outputs to record, a subset of :data:`STEP_OUTPUT_KEYS` and
            :data:`OPTIONAL_STEP_OUTPUT_KEYS` (``None``: all that the step writes). Fewer
            outputs cost less a step (``benchmarks/floor_speed.py``).
        fused: whether a window runs the step fused, its modules' functions called on plain
            tensors with no TensorDict inside the loop (:mod:`~oldpf_td.modules.fused_step`: the
            same draws, outputs and gradients, less overhead a step): ``None`` wherever the
            step allows it (:func:`build_filter`'s composition of the library's own modules,
            no hooks, not the ``marginal`` gradient; otherwise the generic step), ``True``
            always (a ``ValueError`` saying why where the step does not allow it), ``False``
            never. An attribute, which may be changed.
        compile_step: run each step of the fused step through ``torch.compile``
            (:func:`~oldpf_td.modules.fused_step.compiled_steps`: the same random draws, outputs
            equal to float tolerance rather than to the bit). The first window of each new
            shape, gradient mode or model compiles (seconds to a minute on a CPU, less from
            inductor's disk cache); after that a step costs less where the per-operation
            overhead dominates, as for the flow filters at few streams
            (``benchmarks/nfdpf_floor.py``, ``docs/speed.md``). Needs a step that runs fused
            (a ``ValueError`` saying why otherwise). Pre-training such a filter with the
            likelihood objective compiles its densities too (:func:`~oldpf_td.offline.pretrain`).
            An attribute, which may be changed.
        compile_unroll: with ``compile_step``, the steps of a window that each compiled call
            runs, unrolled into one graph (the last call of a window runs the rest; one with
            labels). More steps a call spread the call's own cost (its guards and wrappers,
            about 0.2 ms on a CPU) over more steps, which pays at few streams and small models
            such as the bootstrap filter; the compilation grows with it. An attribute (an
            integer of at least 1, checked when set).

    Raises:
        ValueError: a dimension that is not given and that its part does not state, or an
            unknown output.

    >>> from tensordict.nn import TensorDictSequential
    >>> from oldpf_td.modules import components as c
    >>> from oldpf_td.modules.linear_gaussian import identity_measurement, random_walk_dynamics
    >>> from oldpf_td.modules.priors import GaussianPrior
    >>> from oldpf_td.modules.resampling import Resampler
    >>> dynamics, measurement = random_walk_dynamics(2), identity_measurement(2)
    >>> step = TensorDictSequential(c.Propose(None, dynamics), c.Likelihood(measurement),
    ...                             c.Weigh(bootstrap=True), c.Estimate(), Resampler("systematic"))
    >>> pf = ParticleFilter(step, GaussianPrior(torch.zeros(2), torch.eye(2)), num_particles=50)
    >>> pf.state_dim, pf.obs_dim
    (2, 2)
    """

    #: See ``fused`` above (a class default too, for filters pickled before the attribute).
    fused: bool | None = None
    #: See ``compile_step`` above (a class default too, for filters pickled before it).
    compile_step: bool = False
    #: ``compile_unroll``'s value (a class default too, for filters pickled before it).
    _compile_unroll: int = 1

    def __init__(
        self,
        step: TensorDictSequential,
        prior: nn.Module,
        num_particles: int,
        state_dim: int | None = None,
        obs_dim: int | None = None,
        observation_key: str = "observation",
        outputs: Sequence[str] | None = None,
        fused: bool | None = None,
        compile_step: bool = False,
        compile_unroll: int = 1,
    ) -> None:
        super().__init__()
        check_integer("num_particles", num_particles, 1)
        known = (*STEP_OUTPUT_KEYS, *OPTIONAL_STEP_OUTPUT_KEYS)
        unknown = [] if outputs is None else [k for k in outputs if k not in known]
        if unknown:
            raise ValueError(f"outputs: unknown {unknown}; known: {list(known)}")
        self.outputs = None if outputs is None else tuple(outputs)
        self.step = step
        self.prior = prior
        self.num_particles = num_particles
        self.state_dim = _given_or_stated(state_dim, [prior], "state_dim", "the prior")
        measurements = [m.measurement for m in step.modules() if hasattr(m, "measurement")]
        self.obs_dim = _given_or_stated(obs_dim, measurements, "obs_dim", "the step's measurement model")
        self.observation_key = observation_key
        self.fused = fused
        self.compile_step = compile_step
        self.compile_unroll = compile_unroll

    @property
    def dynamics(self) -> nn.Module:
        """The step's dynamic model (the first component holding one), to read learned values.

        >>> from oldpf_td.modules.linear_gaussian import random_walk_dynamics, identity_measurement
        >>> from oldpf_td.modules.priors import GaussianPrior
        >>> dyn, meas = random_walk_dynamics(2), identity_measurement(2)
        >>> pf = build_filter(dynamics=dyn, measurement=meas,
        ...                   prior=GaussianPrior(torch.zeros(2), torch.eye(2)), num_particles=4)
        >>> pf.dynamics is dyn, pf.measurement is meas, pf.proposal is None
        (True, True, True)
        """
        return self._model("dynamics")

    @property
    def proposal(self) -> nn.Module | None:
        """The step's proposal (``None`` for the bootstrap filter)."""
        return self._model("proposal", required=False)

    @property
    def measurement(self) -> nn.Module:
        """The step's measurement model."""
        return self._model("measurement")

    def _model(self, name: str, required: bool = True) -> nn.Module | None:
        holders = [m for m in self.step.modules() if m is not self.step and hasattr(m, name)]
        found = next((getattr(m, name) for m in holders if getattr(m, name) is not None), None)
        if found is None and required:
            raise AttributeError(f"the filter's step has no component holding a {name!r} model")
        return found

    @property
    def compile_unroll(self) -> int:
        """Steps a compiled call runs (see the class); checked when set."""
        return self._compile_unroll

    @compile_unroll.setter
    def compile_unroll(self, value: int) -> None:
        self._compile_unroll = check_integer("compile_unroll", value, 1)

    def _reference(self) -> torch.Tensor:
        for tensor in (*self.parameters(), *self.buffers()):
            if tensor.is_floating_point():
                return tensor
        return torch.empty(0)

    def init_particles(self, batch_size: int) -> TensorDict:
        """Fresh particles from the prior with uniform normalised log-weights, batch ``[B, N]``.

        The draws keep their graph: a prior whose ``sample`` is computed from learned
        parameters (a stationary prior sharing the dynamics', say) passes the gradient of the
        first window's loss on through its reparameterised draws, in the ``values`` resampling
        gradient. The ``stop_gradient`` and ``marginal`` gradients treat particle values as
        constants, the prior's draws too: the prior gets no gradient from them
        (``docs/model-protocol.md``, the prior).

        Args:
            batch_size: the streams ``B``.
        """
        n = self.num_particles
        x = self.prior.sample(batch_size, n)
        check_output(x, (batch_size, n, self.state_dim), self.prior, "sample(batch_size, num_particles)")
        if detaches_values():
            x = x.detach()
        log_weight = torch.full((batch_size, n), -math.log(n), dtype=x.dtype, device=x.device)
        return TensorDict({"x": x, "log_weight": log_weight}, batch_size=[batch_size, n], device=x.device)

    @property
    def tensor_keys(self) -> FilterKeys:
        """Where :meth:`forward` reads and writes in the TensorDict it is given (see :meth:`set_keys`)."""
        keys = self.__dict__.get("_tensor_keys")
        if keys is None:  # not yet set (or a filter pickled before the keys)
            keys = self.__dict__["_tensor_keys"] = FilterKeys(observation=self.observation_key)
        return keys

    @property
    def in_keys(self) -> list[NestedKey]:
        """What :meth:`forward` reads: the observation, and the state where the window has one."""
        return [self.tensor_keys.observation, self.tensor_keys.particles]

    @property
    def out_keys(self) -> list[NestedKey]:
        """What :meth:`forward` writes: the per-step outputs (the filter's ``outputs``, or
        :data:`STEP_OUTPUT_KEYS` and any optional one its step writes), the state (where it is
        drawn) and the state after each step."""
        recorded = self.outputs or STEP_OUTPUT_KEYS
        keys = self.tensor_keys
        return [*(getattr(keys, name) for name in recorded), keys.particles, next_key(keys.particles)]

    def set_keys(self, **keys: NestedKey) -> ParticleFilter:
        """Rename the keys :meth:`forward` reads and writes; returns the filter.

        Args:
            **keys: ``observation`` (read), ``particles`` (the state: read at the root, written
                under ``"next"``), and the per-step outputs ``estimate``, ``ess``,
                ``log_evidence``, ``resampled``, ``degenerate``, ``ancestor_log_prob`` (written).

        Raises:
            KeyError: a name that is none of those.

        >>> from oldpf_td.modules.linear_gaussian import identity_measurement, random_walk_dynamics
        >>> from oldpf_td.modules.priors import GaussianPrior
        >>> pf = build_filter(dynamics=random_walk_dynamics(2), measurement=identity_measurement(2),
        ...                   prior=GaussianPrior(torch.zeros(2), torch.eye(2)), num_particles=8)
        >>> pf = pf.set_keys(observation="y", particles="cloud", estimate=("filter", "mean"))
        >>> out = pf(TensorDict({"y": torch.randn(1, 3, 2)}, [1, 3]))
        >>> out["filter", "mean"].shape, out["next", "cloud", "x"].shape
        (torch.Size([1, 3, 2]), torch.Size([1, 3, 8, 2]))
        """
        known = [field.name for field in fields(FilterKeys)]
        unknown = [name for name in keys if name not in known]
        if unknown:
            raise KeyError(f"set_keys: unknown {unknown}; known: {known}")
        self.__dict__["_tensor_keys"] = replace(self.tensor_keys, **keys)
        return self

    def forward(
        self,
        tensordict: TensorDictBase,
        *,
        generator: torch.Generator | None = None,
        labels: torch.Tensor | None = None,
    ) -> TensorDictBase:
        """Filter the window ``tensordict`` and write the outputs and the state into it.

        The state travels in the data, as torchrl's recurrent modules carry theirs
        (:mod:`~oldpf_td.modules.particle_state`): the cloud the window starts from is read at
        the first step of ``"particles"`` (drawn from the prior, and written there as a view,
        where the window has none), and the cloud after each step is written under
        ``("next", "particles")``, so ``particles_at(out, -1, ("next", "particles"))`` is the one
        to carry on (or ``with_particles(next_window, ...)``). The per-step outputs are written
        at the root. Keys renamed with :meth:`set_keys`. :meth:`filter` is the same run
        returning ``(outputs, particles)``, which keeps only the last cloud (less memory for a
        long stream without gradients).

        Args:
            tensordict: batch ``[B, L]`` with the observations ``(B, L, d_y)`` (an all-NaN row is a
                missing measurement), and optionally a keyed state under ``"particles"``.
            generator: as in :meth:`filter`.
            labels: as in :meth:`filter`.

        Returns:
            ``tensordict``, with ``estimate`` ``(B, L, d_x)``, ``ess``, ``log_evidence``,
            ``resampled``, ``degenerate`` (or the ``outputs`` the filter was made with) and
            ``("next", "particles")``.

        >>> from oldpf_td.modules.linear_gaussian import identity_measurement, random_walk_dynamics
        >>> from oldpf_td.modules.particle_state import particles_at, with_particles
        >>> from oldpf_td.modules.priors import GaussianPrior
        >>> pf = build_filter(dynamics=random_walk_dynamics(2), measurement=identity_measurement(2),
        ...                   prior=GaussianPrior(torch.zeros(2), torch.eye(2)), num_particles=8)
        >>> stream = TensorDict({"observation": torch.randn(1, 6, 2)}, [1, 6])
        >>> first = pf(stream[:, :3])
        >>> second = pf(with_particles(stream[:, 3:], particles_at(first, -1, ("next", "particles"))))
        >>> first["estimate"].shape, second["next", "particles", "log_weight"].shape
        (torch.Size([1, 3, 2]), torch.Size([1, 3, 8]))
        """
        keys = self.tensor_keys
        window = self.observation_window(tensordict, keys.observation)
        state_key = keys.particles
        given = state_key in tensordict.keys(include_nested=True)
        particles = particles_at(tensordict, 0, state_key) if given else None
        outputs, _, first, steps = self._filtered(window, particles, generator, labels, keep_clouds=True)
        if not given:
            with_particles(tensordict, first, state_key)
        for name, value in outputs.items():
            tensordict.set(getattr(keys, name), value)
        tensordict.set(next_key(state_key), steps)
        return tensordict

    def observation_window(self, tensordict: TensorDictBase, key: NestedKey) -> TensorDict:
        """The window of ``tensordict`` (batch ``[B, L]``) the filter runs on: its ``key`` entry
        under the filter's ``observation_key``, nothing else.

        Raises:
            ValueError: not a TensorDict of batch ``[B, L]``.
            KeyError: no ``key``.
        """
        if not isinstance(tensordict, TensorDictBase) or tensordict.batch_dims != 2:
            got = (
                list(tensordict.batch_size)
                if isinstance(tensordict, TensorDictBase)
                else type(tensordict).__name__
            )
            raise ValueError(f"window: expected a TensorDict of batch size [B, L], got {got}")
        if key not in tensordict.keys(include_nested=True):
            raise KeyError(f"window: missing key {key!r}")
        return TensorDict(
            {self.observation_key: tensordict.get(key)},
            batch_size=tensordict.batch_size,
            device=tensordict.device,
        )

    def filter(
        self,
        window: TensorDictBase,
        particles: TensorDictBase | None = None,
        *,
        generator: torch.Generator | None = None,
        labels: torch.Tensor | None = None,
    ) -> tuple[TensorDict, TensorDictBase]:
        """Filter one window.

        Args:
            window: batch ``[B, L]`` with ``observation`` ``(B, L, d_y)``; an all-NaN
                row ``observation[b, t]`` is a missing measurement.
            particles: the carried particle state, batch ``[B, N]``; ``None``
                draws fresh particles from the prior.
            generator: where the filter's random draws (prior, proposal, resampling) come
                from, advanced by the call (see :func:`drawing_from`); ``None``: torch's
                default generator. Two calls over consecutive windows with one generator
                draw exactly what one call over the joined window draws.
            labels: ``(B, L, d_x)`` exact states on some steps, NaN rows on the others
                (:func:`~oldpf_td.data.labels.labelled_rows`). After a labelled step has
                written its outputs, the cloud is conditioned on its label: every particle
                is set to it, with uniform weights (the posterior of an exact label), so
                the next step starts from the true state. The outputs of a labelled step
                stay the filter's own (its estimate before the label), so an error measured
                there is not zero by construction. ``None``: no labels.

        Returns:
            ``(outputs, particles)``: outputs of batch ``[B, L]`` with ``estimate``
            ``(B, L, d_x)``, ``ess``, ``log_evidence``, ``resampled`` and
            ``degenerate`` (and ``ancestor_log_prob`` when the resampler records
            it), or only the ``outputs`` the filter was made with; and the particle state
            after the last step.
        """
        outputs, last, _, _ = self._filtered(window, particles, generator, labels, keep_clouds=False)
        return outputs, last

    def _filtered(
        self,
        window: TensorDictBase,
        particles: TensorDictBase | None,
        generator: torch.Generator | None,
        labels: torch.Tensor | None,
        keep_clouds: bool,
    ) -> tuple[TensorDict, TensorDictBase, TensorDictBase, TensorDict | None]:
        """The checked run of :meth:`filter`: its outputs, the last cloud, the cloud it started
        from (``particles``, or the prior's draw) and, with ``keep_clouds``, the cloud after each
        step (keyed, batch ``[B, L]``; else ``None``)."""
        observation, observed = self._checked_observation(window)
        if particles is not None:
            self._check_particles(particles, observation.shape[0])
        checked = None if labels is None else self._checked_labels(labels, observation)
        batch, length = observation.shape[:2]
        clouds = _StepOutputs(length, not torch.is_grad_enabled(), every_key=True) if keep_clouds else None
        with drawing_from(generator):
            if particles is None:
                particles = self.init_particles(batch)
            outputs, last = self._run(observation, observed, particles, checked, clouds)
        steps = None if clouds is None else clouds.tensordict(batch, particles.device)
        return outputs, last, particles, steps

    def _run(
        self,
        observation: torch.Tensor,
        observed: torch.Tensor | None,
        particles: TensorDictBase,
        labels: Labels | None = None,
        clouds: _StepOutputs | None = None,
    ) -> tuple[TensorDict, TensorDictBase]:
        fused = self._fused_step(particles)
        if fused is not None:
            return self._run_fused(fused, observation, observed, particles, labels, clouds)
        batch, length = observation.shape[:2]
        root = TensorDict({"particles": particles}, batch_size=[batch], device=particles.device)
        outputs = _StepOutputs(length, preallocate=not torch.is_grad_enabled(), keys=self.outputs)
        # Rows of the checked window have batch ``[B]``: unless they must move to the
        # particles' device, they are set without re-validation.
        set_row = set_computed if root.device in (None, observation.device) else TensorDict.set
        for t in range(length):
            set_row(root, self.observation_key, observation[:, t])
            if observed is not None:
                set_row(root, "observed", observed[:, t])
            root = self.step(root)
            outputs.record(t, root)
            if labels is not None:
                _condition_on_labels(root, labels, t)
            if clouds is not None:
                clouds.record(t, root.get("particles"))
        return outputs.tensordict(batch, particles.device), root.get("particles")

    def _checked_labels(self, labels: torch.Tensor, observation: torch.Tensor) -> Labels:
        """The checked labels (NaN rows zero-filled, their labelled mask)."""
        expected = (*observation.shape[:2], self.state_dim)
        if tuple(labels.shape) != expected:
            raise ValueError(f"labels: expected shape {expected}, got {tuple(labels.shape)}")
        if labels.dtype != observation.dtype or labels.device != observation.device:
            raise ValueError(
                f"labels: expected dtype {observation.dtype} on {observation.device}, "
                f"got {labels.dtype} on {labels.device}"
            )
        mask = labelled_rows(labels, key="labels")
        return Labels(torch.nan_to_num(labels), mask, mask.any(0).tolist())

    def _fused_step(self, particles: TensorDictBase | None) -> FusedStep | None:
        """The fused step for this window, or ``None`` for the generic one (see ``fused``)."""
        if self.fused is False:
            if self.compile_step:
                raise ValueError("compile_step=True compiles the fused step, and fused is False")
            return None
        fused = fuse(self.step, self.observation_key, self.outputs, STEP_OUTPUT_KEYS, particles)
        if isinstance(fused, str):
            for name in ("fused", "compile_step"):
                if getattr(self, name):
                    raise ValueError(f"{name}=True: the step cannot run fused: {fused}")
            self._warn_generic_once(fused)
            return None
        return fused

    def _warn_generic_once(self, reason: str) -> None:
        """Say once per filter and reason why it runs the generic (slower) step."""
        warned = self.__dict__.setdefault("_generic_step_reasons", set())
        if reason in warned or current_mode() in CLOUD_KEEPING_MODES:  # generic by design
            return
        warned.add(reason)
        warnings.warn(
            f"ParticleFilter runs the generic step, not the fused one (slower a step): {reason}. "
            "Pass fused=False to choose the generic step without this warning.",
            GenericStepWarning,
            stacklevel=2,
        )

    def _run_fused(
        self,
        fused: FusedStep,
        observation: torch.Tensor,
        observed: torch.Tensor | None,
        particles: TensorDictBase | None,
        labels: Labels | None,
        clouds: _StepOutputs | None,
    ) -> tuple[TensorDict, TensorDict]:
        """``_run`` through the fused step: the same draws, outputs and particle state."""
        batch, length = observation.shape[:2]
        device = particles.device
        if device is not None and observation.device != device:  # as the generic step's rows move
            observation = observation.to(device)
            observed = None if observed is None else observed.to(device)
        outputs = _StepOutputs(
            length,
            preallocate=not torch.is_grad_enabled(),
            keys=self.outputs,
            buffer_steps=_FUSED_BUFFER_STEPS,
        )
        x, log_weight = fused.run(
            particles.get("x"),
            particles.get("log_weight"),
            observation,
            observed,
            outputs.record,
            labels,
            compiled=self.compile_step,
            unroll=self.compile_unroll,
            record_cloud=None if clouds is None else _cloud_recorder(clouds),
        )
        state = new_particles({"x": x, "log_weight": log_weight}, x, device)
        return outputs.tensordict(batch, device), state

    def _checked_observation(self, window: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor | None]:
        if not isinstance(window, TensorDictBase) or window.batch_dims != 2:
            raise ValueError("window: expected a TensorDict with batch size [B, L]")
        if self.observation_key not in window:
            raise KeyError(f"window: missing key {self.observation_key!r}")
        observation = window.get(self.observation_key)
        batch, length = window.batch_size
        if length < 1:
            raise ValueError("window: length L must be >= 1")
        expected = (batch, length, self.obs_dim)
        if tuple(observation.shape) != expected:
            raise ValueError(
                f"{self.observation_key!r}: expected shape {expected}, got {tuple(observation.shape)}"
            )
        reference = self._reference()
        if reference.numel() and (
            observation.dtype != reference.dtype or observation.device != reference.device
        ):
            raise ValueError(
                f"{self.observation_key!r}: expected dtype {reference.dtype} on {reference.device}, "
                f"got {observation.dtype} on {observation.device}"
            )
        if bool(torch.isinf(observation).any()):
            where = torch.isinf(observation).nonzero()[0].tolist()
            raise ValueError(f"{self.observation_key!r}: infinite value at (b, t, k) = {tuple(where)}")
        return split_missing(observation, self.observation_key)

    def _check_particles(self, particles: TensorDictBase, batch: int) -> None:
        expected = (batch, self.num_particles)
        if tuple(particles.batch_size) != expected:
            raise ValueError(
                f"particles: expected batch size {list(expected)}, got {list(particles.batch_size)}"
            )
        for key in ("x", "log_weight"):
            if key not in particles.keys():
                raise KeyError(f"particles: missing key {key!r} (expected 'x' and 'log_weight')")
        x, log_weight = particles.get("x"), particles.get("log_weight")
        if x.shape[-1] != self.state_dim:
            raise ValueError(f"particles 'x': expected last dimension {self.state_dim}, got {tuple(x.shape)}")
        reference = self._reference()
        if reference.numel() and (x.dtype != reference.dtype or x.device != reference.device):
            raise ValueError(
                f"particles 'x': expected dtype {reference.dtype} on {reference.device}, "
                f"got {x.dtype} on {x.device}"
            )
        if not bool(torch.isfinite(x).all()) or bool(torch.isnan(log_weight).any()):
            raise ValueError("particles: non-finite 'x' or NaN 'log_weight' in the carried particle state")
