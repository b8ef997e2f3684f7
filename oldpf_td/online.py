"""Online learning over a stream, window by window (the paper's Algorithm 1).

Filter ``L`` steps with the current parameters (recording the estimates), take ``K`` optimiser
steps on the window's loss, then carry the particles (detached) into the next window. The
methods are a registry (:mod:`oldpf_td.methods`: ``pretrained``, ``ol_dpf``, ``oracle``,
``replay``, ``semi``), and any torchrl ``LossModule`` can be learned from
(``OnlineLearner(..., loss_module=...)``). Research add-ons plug in (``plugins=``, see
:class:`OnlineLearner`): a loss term added to each optimiser step, an action after it, their
settings in the checkpoint set-up and their state in the checkpoints; the add-ons themselves
live in :mod:`oldpf_td.addons`, of which this module imports nothing.

Checkpoints (model, optimiser, particles, RNG state, metrics) are written at window
boundaries, atomically and checksummed (:mod:`oldpf_td.checkpoints`), and a resumed run
continues exactly as the uninterrupted run would: over the same stream, or over one that has
grown since (a live recording). A checkpoint of another set-up, or of another stream, is
refused with every differing value named.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase

from oldpf_td.checkpoints import (
    SetupMismatchError,
    StreamFingerprint,
    module_structure,
    read_checkpoint,
    setup_differences,
    write_checkpoint,
)
from oldpf_td.checks import check_integer
from oldpf_td.data.normalisation import RunningObservationNorm
from oldpf_td.data.windows import RollingWindows
from oldpf_td.methods import Method, get_method, total_loss
from oldpf_td.modules.filter import ParticleFilter, drawing_from
from oldpf_td.modules.particle_state import carrying
from oldpf_td.optim import check_grad_clip, clip_gradients, guard_finite

__all__ = [
    "AfterEachStep",
    "LearningOptions",
    "OnlineLearner",
    "OnlineResult",
    "Recording",
    "scheduler_steps",
    "step_errors",
]


def step_errors(estimate: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
    """Per-step error ``||x_hat_t - x_t||_2`` over all state dimensions, ``(B, L)``.

    >>> step_errors(torch.zeros(1, 1, 2), torch.tensor([[[3.0, 4.0]]])).tolist()
    [[5.0]]
    """
    return (estimate - state).norm(dim=-1)


@dataclass
class OnlineResult:
    """What an online run produced.

    Attributes:
        errors: per-step errors ``(B, T)`` where ground truth exists (else empty).
        evidence: each stream's ELBO per window ``(B, K)`` (the window's summed
            ``log_evidence``; ``NaN`` for windows not run), e.g. for
            :func:`~oldpf_td.addons.selection.select_by_evidence`.
        metrics: per-window scalar metrics, one dict per window.
        particles: the final particle state.
        wall_time: seconds spent in the run (this process only).
        pass_errors: every pass's ``errors``, ``(P, B, T)`` for ``P`` passes
            (:meth:`OnlineLearner.run`'s ``passes``; ``(P, 0)`` without ground truth).
        pass_evidence: every pass's ``evidence``, ``(P, B, K)``.
        parameters: with :class:`OnlineLearner`'s ``record_parameters``, one dict a window
            (aligned with ``metrics``): the recorded values after the window's optimiser steps,
            the values the next window filters with (detached copies on the CPU);
            :meth:`parameter_history` stacks one of them over the windows.

    With several passes, ``errors``, ``evidence`` and ``particles`` are the last pass's,
    ``metrics`` and ``parameters`` hold every pass's windows in order (each metrics dict with
    its ``"pass"``, from 0), and ``wall_time`` is their total.
    """

    errors: torch.Tensor
    evidence: torch.Tensor = field(default_factory=lambda: torch.empty(0))
    metrics: list[dict[str, float]] = field(default_factory=list)
    particles: TensorDictBase | None = None
    wall_time: float = 0.0
    pass_errors: torch.Tensor = field(default_factory=lambda: torch.empty(0))
    pass_evidence: torch.Tensor = field(default_factory=lambda: torch.empty(0))
    parameters: list[dict[str, torch.Tensor]] = field(default_factory=list)

    def parameter_history(self, name: str) -> torch.Tensor:
        """The recorded parameter ``name`` over the windows, ``(W, *shape)`` (see ``parameters``).

        Raises:
            KeyError: ``name`` was not recorded (the message lists what was).

        >>> result = OnlineResult(torch.empty(0), parameters=[{"a": torch.zeros(2)}, {"a": torch.ones(2)}])
        >>> result.parameter_history("a").tolist()
        [[0.0, 0.0], [1.0, 1.0]]
        """
        recorded = sorted(self.parameters[0]) if self.parameters else []
        if name not in recorded:
            raise KeyError(
                f"parameter {name!r} was not recorded; recorded: {recorded} "
                "(OnlineLearner's record_parameters)"
            )
        return torch.stack([values[name] for values in self.parameters])

    def averaged_parameters(self, start: float = 0.5) -> dict[str, torch.Tensor]:
        """The Polyak average of each recorded parameter over the windows from ``start`` on.

        The mean of the iterates of the last ``1 - start`` of the windows (``start = 0.5``:
        the second half), the estimate to report after online maximum likelihood with a
        decreasing step (:func:`~oldpf_td.optim.decreasing_step`): it averages out the
        iterates' noise, which the last iterate keeps.

        Args:
            start: the fraction of the windows left out, in ``[0, 1)``.

        Raises:
            ValueError: ``start`` outside ``[0, 1)``, or nothing recorded.

        >>> windows = [{"a": torch.tensor(float(k))} for k in range(4)]
        >>> result = OnlineResult(torch.empty(0), parameters=windows)
        >>> result.averaged_parameters()["a"].item()  # windows 2 and 3
        2.5
        """
        if not 0.0 <= start < 1.0:
            raise ValueError(f"start: expected a fraction in [0, 1), got {start}")
        if not self.parameters:
            raise ValueError("no parameters were recorded (OnlineLearner's record_parameters)")
        first = math.floor(start * len(self.parameters))
        return {name: self.parameter_history(name)[first:].mean(0) for name in self.parameters[0]}


def scheduler_steps(
    stream: TensorDictBase | int,
    window_length: int,
    steps_per_window: int = 1,
    passes: int = 1,
    interval: str = "step",
) -> int:
    """How many times :class:`OnlineLearner` steps its ``lr_scheduler`` over a run.

    A schedule defined by its length (``OneCycleLR``'s ``total_steps``, a decay to a tenth by
    the end) needs this number before the learner exists. With ``interval="step"`` (the
    learner's ``scheduler_interval``) it is one step per optimiser step: ``steps_per_window``
    per window, the last shorter window included, times ``passes``; with ``"pass"``, ``passes``.

    Args:
        stream: the stream the run goes over (batch ``[B, T]``), or its length ``T``.
        window_length: the learner's ``window_length``.
        steps_per_window: the learner's ``steps_per_window``.
        passes: :meth:`OnlineLearner.run`'s ``passes``.
        interval: the learner's ``scheduler_interval``.

    Raises:
        ValueError: a length, count or interval out of range, naming it.

    >>> scheduler_steps(100, window_length=30, passes=2)  # 4 windows (the last of 10 steps) a pass
    8
    >>> optimizer = torch.optim.Adam([torch.zeros(1, requires_grad=True)], lr=0.1)
    >>> cycle = torch.optim.lr_scheduler.OneCycleLR(optimizer, 0.1, total_steps=scheduler_steps(100, 10))
    """
    length = stream.batch_size[1] if isinstance(stream, TensorDictBase) else stream
    check_integer("stream length", length, 1)
    check_integer("window_length", window_length, 1)
    check_integer("steps_per_window", steps_per_window, 1)
    check_integer("passes", passes, 1)
    _check_interval(interval)
    if interval == "pass":
        return passes
    return math.ceil(length / window_length) * steps_per_window * passes


@dataclass(frozen=True)
class LearningOptions:
    """How an :class:`OnlineLearner` learns from each window (the defaults: one plain step).

    Attributes:
        steps_per_window: ``K`` optimiser steps per window (the paper: 1). The window's first
            pass gives the recorded estimates and the particles carried on; the further
            passes only learn.
        grad_clip: max gradient norm (``None``: no clipping); with ``ensemble_size``, of each
            member's gradient, so members stay independent.
        ensemble_size: independent members ``E`` (see :mod:`oldpf_td.modules.nets`).
        observation_norm: a causal per-stream re-normalisation of the observations
            (:class:`~oldpf_td.data.normalisation.RunningObservationNorm`): each window is
            mapped with the statistics of the windows before it, then added to them.
        elbo_options: keyword arguments of :class:`~oldpf_td.objectives.OnlineELBOLoss` for the
            ELBO methods (``ol_dpf``, ``semi``: ``resampling_gradient``, ``score_baseline``,
            ``score_horizon``, ``backward_draws``).
        loss_options: further options of the method's loss (``semi``: ``label_scale``,
            ``weight``, ``label_key``).
        lr_scheduler: a torch learning-rate scheduler of the learner's optimiser (``step()``
            without arguments: not ``ReduceLROnPlateau``), stepped as ``scheduler_interval``
            says; its state is in the checkpoints.
        scheduler_interval: ``"step"``: after every optimiser step (``steps_per_window`` a
            window); ``"pass"``: once at the end of each pass over the stream (of each
            :meth:`OnlineLearner.run`, and of each of its ``passes``). :func:`scheduler_steps`
            counts the scheduler's steps over a run, for a schedule defined by its length.

    >>> LearningOptions(steps_per_window=2, grad_clip=10.0).steps_per_window
    2
    """

    steps_per_window: int = 1
    grad_clip: float | None = None
    ensemble_size: int | None = None
    observation_norm: RunningObservationNorm | None = None
    elbo_options: Mapping[str, Any] | None = None
    loss_options: Mapping[str, Any] | None = None
    lr_scheduler: torch.optim.lr_scheduler.LRScheduler | None = None
    scheduler_interval: str = "step"


@dataclass(frozen=True)
class Recording:
    """What an :class:`OnlineLearner` keeps beyond its :class:`OnlineResult`.

    Attributes:
        logger: a torchrl logger (``log_scalar(name, value, step)``) or ``None``.
        metric_prefix: prefix of the logged metric names (default: the method).
        record_parameters: what to record after each window's optimiser steps, into
            :attr:`OnlineResult.parameters`: names of the filter's parameters (as
            ``particle_filter.named_parameters()`` names them; an unknown name is refused,
            listing the known ones), or a callable ``record(learner) -> {name: tensor}`` (a
            transform of them, such as a variance from its log). ``None``: nothing. The values
            are detached copies on the CPU; a checkpoint keeps them, so a resumed run's record
            is the uninterrupted run's.
        checkpoint_path: file for checkpoints (``None``: none; checksummed,
            :mod:`oldpf_td.checkpoints`).
        checkpoint_every: windows between checkpoints.

    >>> Recording(checkpoint_path="run.pt", checkpoint_every=5).checkpoint_every
    5
    """

    logger: Any = None
    metric_prefix: str | None = None
    record_parameters: Sequence[str] | Callable[[Any], Mapping[str, torch.Tensor]] | None = None
    checkpoint_path: str | Path | None = None
    checkpoint_every: int = 50


class AfterEachStep:
    """A plug-in that calls ``function(learner, window_index)`` after every optimiser step
    (a projection of the parameters, a custom record).

    Args:
        function: called as ``function(learner, window_index)``.

    >>> calls = []
    >>> AfterEachStep(lambda learner, index: calls.append(index)).after_step(None, 3)
    >>> calls
    [3]
    """

    def __init__(self, function: Callable[[Any, int], None]) -> None:
        if not callable(function):
            raise ValueError(f"AfterEachStep: expected a callable, got {type(function).__name__}")
        self.function = function

    def after_step(self, learner: Any, window_index: int) -> None:
        """Call the function."""
        self.function(learner, window_index)


def _checked_option(value: Any, kind: type, name: str) -> Any:
    """``value``, or ``kind()`` for ``None``; anything else is refused by name."""
    if value is None:
        return kind()
    if not isinstance(value, kind):
        raise ValueError(f"{name}: expected a {kind.__name__} (or None), got {type(value).__name__}")
    return value


class OnlineLearner:
    """Run one online method over a stream, window by window.

    Args:
        particle_filter: the (pre-trained) filter.
        method: a registered method's name (:func:`~oldpf_td.methods.method_names`) or a
            :class:`~oldpf_td.methods.Method`; with ``loss_module``, only a name for the
            metrics and checkpoints.
        optimizer: required unless the method does not learn (``pretrained``).
        window_length: ``L``.
        loss_module: learn from this torchrl ``LossModule`` instead of the method's: it takes
            one TensorDict, the window with the cloud it starts from as a keyed state under
            ``"particles"`` (none in the first window: the prior;
            :func:`~oldpf_td.objectives.common.carried_particles` reads it), and returns its
            scalar ``loss_*`` terms (summed), the ``estimate``, ``log_evidence``, ``ess_mean``,
            ``resampling_rate`` and the carried ``particles``, as the library's losses do.
        options: how it learns from each window (:class:`LearningOptions`: optimiser steps a
            window, clipping, ensemble members, observation re-normalisation, the loss's options,
            a learning-rate schedule); ``None``: the defaults.
        records: what it keeps (:class:`Recording`: a logger, recorded parameters,
            checkpoints); ``None``: nothing beyond :class:`OnlineResult`.
        plugins: add-ons to the loop, called in this order (a plug-in object serves one
            learner). A plug-in is any object with any of these methods:

            - ``attach(learner)``: called once, when the learner is made (its
              ``parameters``, the optimiser's, are then those before any online step);
            - ``extra_loss(learner, where) -> Tensor | None``: a scalar added to each
              optimiser step's loss (``None``: nothing this step); ``where`` names the
              window and method for error messages. A method that does not learn from the
              window (``Method.learns_from_window`` false: ``replay``) learns from these
              terms alone and needs a plug-in with ``extra_loss``; one that never learns
              (``pretrained``) refuses such a plug-in;
            - ``before_window(learner, window, particles, window_index)``: before a learning
              method learns from a window (``window`` as the loss sees it, ``particles`` the
              carried state, ``None`` on the first window);
            - ``review(learner, window, particles, output, window_index) -> TensorDict | None``:
              sees the window's first learning pass (``output``, the loss module's) before its
              optimiser step; what it returns is recorded and carried for the window in its
              place (for example a pass with other parameters), ``None`` keeps the pass's;
            - ``after_step(learner, window_index)``: after each optimiser step (a function
              alone: :class:`AfterEachStep`);
            - ``metrics(learner, window_index) -> dict[str, float]``: entries joined to each
              window's metrics (logged, and in :attr:`OnlineResult.metrics`);
            - ``setup() -> dict``: entries joined to the checkpoint set-up (:meth:`setup`),
              so a resume with other settings, or without the plug-in, is refused naming
              them; a name the set-up already has is refused;
            - ``state_dict()`` / ``load_state_dict(state)``: saved in and restored from
              the checkpoints.

            :mod:`oldpf_td.addons` has the library's: ``ParameterAnchor(rate)`` (pull the
            parameters toward their pre-trained values), ``SupervisedReplay(draws)``
            (rehearse the labelled pre-training set) and ``EvidenceGate()`` (filter with
            parameters that change only on held-out evidence; see :mod:`oldpf_td.addons.gate`).

    >>> from oldpf_td.modules.nfdpf import nf_dpf
    >>> from oldpf_td.modules.priors import GaussianPrior
    >>> from oldpf_td.objectives import OnlineELBOLoss
    >>> from oldpf_td.optim import make_optimizer
    >>> pf = nf_dpf(2, 2, GaussianPrior(torch.zeros(2), torch.eye(2)), num_particles=8, hidden=(4,))
    >>> steps = []
    >>> learner = OnlineLearner(pf, "my_elbo", make_optimizer(pf.parameters()),
    ...                         loss_module=OnlineELBOLoss(pf),
    ...                         plugins=[AfterEachStep(lambda learner, i: steps.append(i))])
    >>> run = learner.run(TensorDict({"observation": torch.randn(2, 30, 2)}, [2, 30]))
    >>> steps
    [0, 1, 2]

    A plug-in that adds a penalty on the parameters' size to every step, reports it per
    window and names its weight in the checkpoint set-up:

    >>> class L2:
    ...     def __init__(self, weight):
    ...         self.weight, self.last = weight, math.nan
    ...     def extra_loss(self, learner, where):
    ...         penalty = sum(p.square().sum() for p in learner.parameters)
    ...         self.last = penalty.item()
    ...         return self.weight * penalty
    ...     def metrics(self, learner, window_index):
    ...         return {"l2": self.last}
    ...     def setup(self):
    ...         return {"l2_weight": self.weight}
    >>> learner = OnlineLearner(pf, "ol_dpf", make_optimizer(pf.parameters()), plugins=[L2(1e-3)])
    >>> stream = TensorDict({"observation": torch.randn(2, 30, 2)}, [2, 30])
    >>> run = learner.run(stream)
    >>> [m["l2"] > 0 for m in run.metrics], learner.setup(stream)["l2_weight"]
    ([True, True, True], 0.001)
    """

    def __init__(
        self,
        particle_filter: ParticleFilter,
        method: str | Method = "ol_dpf",
        optimizer: torch.optim.Optimizer | None = None,
        *,
        window_length: int = 10,
        loss_module: torch.nn.Module | None = None,
        options: LearningOptions | None = None,
        records: Recording | None = None,
        plugins: Sequence[Any] = (),
    ) -> None:
        options = _checked_option(options, LearningOptions, "options")
        records = _checked_option(records, Recording, "records")
        steps_per_window, grad_clip = options.steps_per_window, options.grad_clip
        lr_scheduler, scheduler_interval = options.lr_scheduler, options.scheduler_interval
        checkpoint_every = records.checkpoint_every
        spec = _method_spec(method, loss_module)
        _check_scheduler(lr_scheduler, optimizer, scheduler_interval)
        if spec.learns and optimizer is None:
            raise ValueError(f"method {spec.name!r} needs an optimizer")
        plugins = list(plugins)
        adding = [type(p).__name__ for p in plugins if callable(getattr(p, "extra_loss", None))]
        if not spec.learns_from_window and spec.learns and not adding:
            raise ValueError(
                f"method {spec.name!r} needs replay trajectories (replay.weight > 0): it learns from "
                "the plug-ins' extra losses alone, and none has one"
            )
        if not spec.learns and adding:
            names = ", ".join(adding)
            raise ValueError(f"method {spec.name!r} never learns: it takes no plug-in's extra loss ({names})")
        check_integer("window_length", window_length, 1)
        if steps_per_window < 1:
            raise ValueError(f"steps_per_window must be >= 1, got {steps_per_window}")
        check_grad_clip(grad_clip)
        check_integer("checkpoint_every", checkpoint_every, 1)
        self.particle_filter = particle_filter
        self.spec, self.method = spec, spec.name
        self.optimizer = optimizer
        self.window_length = window_length
        self.steps_per_window = steps_per_window
        self.grad_clip = grad_clip
        self.ensemble_size = options.ensemble_size
        self.logger = records.logger
        self.checkpoint_path = None if records.checkpoint_path is None else Path(records.checkpoint_path)
        self.checkpoint_every = checkpoint_every
        self.prefix = records.metric_prefix or spec.name
        self.observation_norm = options.observation_norm
        # The options are the set-up's only where the method's loss uses them.
        self.elbo_options = dict(options.elbo_options or {}) if spec.takes_options else {}
        self.loss_options = dict(options.loss_options or {}) if spec.takes_options else {}
        loss_settings = {**self.elbo_options, **self.loss_options}
        self.loss_module = loss_module or spec.make_loss(particle_filter, self.ensemble_size, loss_settings)
        self.parameters = (
            [] if optimizer is None else [p for group in optimizer.param_groups for p in group["params"]]
        )
        self.plugins = plugins
        self.lr_scheduler, self.scheduler_interval = lr_scheduler, scheduler_interval
        self.record_parameters = _parameter_recorder(particle_filter, records.record_parameters)
        for plugin in self._plugins_with("attach"):
            plugin.attach(self)

    def _plugins_with(self, name: str) -> list[Any]:
        """The plug-ins that have the method ``name``, in order."""
        return [plugin for plugin in self.plugins if callable(getattr(plugin, name, None))]

    def run(
        self,
        stream: TensorDictBase,
        particles: TensorDictBase | None = None,
        resume: bool = False,
        progress: bool = False,
        stop_after: int | None = None,
        generator: torch.Generator | None = None,
        passes: int = 1,
    ) -> OnlineResult:
        """Filter and learn over ``stream`` (batch ``[B, T]``), ``passes`` times.

        Args:
            stream: observations, and ``state`` for evaluation and the oracle.
            particles: initial particle state (``None``: from the prior).
            resume: continue from ``checkpoint_path`` if it exists. The checkpoint must be
                of this set-up (:meth:`setup`) and of the start of ``stream``: the stream it
                was saved over, or that stream grown since (same first steps, more of
                them), which continues at the first window the checkpoint has not seen. A
                checkpoint ending on a shorter last window continues only over the same
                stream; follow a growing stream in whole windows.
            progress: show a progress bar.
            stop_after: stop after this many windows (simulates an interruption).
            generator: where every random draw of the run comes from (the filter's, the loss
                module's and the plug-ins'), advanced by it (see
                :func:`~oldpf_td.modules.filter.drawing_from`); ``None``: torch's default
                generator. Two runs from the same parameters with equally seeded generators
                are identical to the bit. A checkpoint saves the state of the stream the run
                draws from, and ``resume`` puts it back there (into ``generator`` where given).
            passes: how many times to go over ``stream`` (a short recorded series learned
                from several times). Each pass restarts the particle cloud: it starts from
                ``particles`` (the prior where ``None``), as the first pass did, at the first
                window. Everything else carries on from the pass before: the parameters, the
                optimiser's state (its moments), the scheduler, the plug-ins' state, the
                observation norm's statistics and ``generator``'s stream (not re-seeded). So
                ``passes=K`` is ``K`` calls of ``run`` in a row, to the bit; the plug-ins see
                each pass's window indices from 0, and the logger's step goes
                on counting windows over the passes. Checkpoints are single-pass:
                ``passes > 1`` refuses a ``checkpoint_path``, ``resume`` and ``stop_after``.
                See :class:`OnlineResult` for what a run of several passes returns.

        Raises:
            oldpf_td.checkpoints.CheckpointError: the checkpoint is unreadable, corrupted
                or of another format version.
            oldpf_td.checkpoints.SetupMismatchError: it is of another set-up or stream;
                the message lists each differing value, and nothing was loaded.
            ValueError: ``passes < 1``, or ``passes > 1`` with a checkpoint, ``resume`` or
                ``stop_after``.

        Three passes over a short series with Adam and a learning rate halved each pass:

        >>> from oldpf_td.modules.nfdpf import nf_dpf
        >>> from oldpf_td.modules.priors import GaussianPrior
        >>> pf = nf_dpf(2, 2, GaussianPrior(torch.zeros(2), torch.eye(2)), num_particles=8, hidden=(4,))
        >>> optimizer = torch.optim.Adam(pf.parameters(), lr=1e-3)
        >>> halve = torch.optim.lr_scheduler.StepLR(optimizer, step_size=1, gamma=0.5)
        >>> options = LearningOptions(lr_scheduler=halve, scheduler_interval="pass")
        >>> learner = OnlineLearner(pf, "ol_dpf", optimizer, options=options)
        >>> stream = TensorDict({"observation": torch.randn(2, 30, 2)}, [2, 30])
        >>> run = learner.run(stream, passes=3, generator=torch.Generator().manual_seed(0))
        >>> run.pass_evidence.shape, [m["pass"] for m in run.metrics], optimizer.param_groups[0]["lr"]
        (torch.Size([3, 2, 3]), [0, 0, 0, 1, 1, 1, 2, 2, 2], 0.000125)
        """
        check_integer("passes", passes, 1)
        if passes > 1:
            refused = [
                name
                for name, given in (
                    ("checkpoint_path", self.checkpoint_path is not None),
                    ("resume", resume),
                    ("stop_after", stop_after is not None),
                )
                if given
            ]
            if refused:
                raise ValueError(
                    f"passes={passes}: a run of several passes writes and resumes no checkpoint, and "
                    f"is not stopped early; drop {', '.join(refused)} (or run the passes one call at a time)"
                )
        results = []
        for index in range(passes):
            windows_before = index * len(RollingWindows(stream, self.window_length)) if passes > 1 else 0
            result = self._run_pass(
                stream, particles, resume, progress, stop_after, generator, windows_before
            )
            if passes > 1:
                for metrics in result.metrics:
                    metrics["pass"] = index
            if self.lr_scheduler is not None and self.scheduler_interval == "pass":
                self.lr_scheduler.step()
            results.append(result)
        last = results[-1]
        last.pass_errors = torch.stack([r.errors for r in results])
        last.pass_evidence = torch.stack([r.evidence for r in results])
        if passes > 1:
            last.metrics = [metrics for r in results for metrics in r.metrics]
            last.parameters = [values for r in results for values in r.parameters]
            last.wall_time = sum(r.wall_time for r in results)
        return last

    def _run_pass(
        self,
        stream: TensorDictBase,
        particles: TensorDictBase | None,
        resume: bool,
        progress: bool,
        stop_after: int | None,
        generator: torch.Generator | None,
        windows_before: int,
    ) -> OnlineResult:
        """One pass of :meth:`run` over ``stream``; ``windows_before`` counts the windows of the
        passes before (for the logger's step)."""
        if stream.batch_dims != 2:
            raise ValueError(f"stream: expected batch size [B, T], got {list(stream.batch_size)}")
        if stream.batch_size[1] < self.window_length:
            raise ValueError(
                f"stream of {stream.batch_size[1]} steps is shorter than one window ({self.window_length})"
            )
        has_truth = "state" in stream.keys()
        for key in self.spec.needs:
            if key not in stream.keys():
                raise KeyError(f"method {self.method!r} needs the key {key!r} in the stream")
        setup = self.setup(stream)
        batch, total = stream.batch_size
        errors = torch.full((batch, total), math.nan) if has_truth else torch.empty(0)
        evidence = torch.full((batch, len(RollingWindows(stream, self.window_length))), math.nan)
        result = OnlineResult(errors=errors, evidence=evidence)
        # Every draw of the run (the filter's, the plug-ins') and a resumed checkpoint's
        # generator state go through ``generator`` where one is given.
        with drawing_from(generator):
            fingerprint, start_window = StreamFingerprint(), 0
            if resume and self.checkpoint_path is not None and self.checkpoint_path.exists():
                start_window, particles = self._resume(stream, setup, fingerprint, result)
            windows = RollingWindows(stream, self.window_length, start_window)
            iterator = _progress(windows, progress, self.method)
            started = time.perf_counter()
            for offset, window in enumerate(iterator):
                index = start_window + offset
                seen = window if self.observation_norm is None else self.observation_norm(window)
                particles, metrics = self._process(seen, particles, result, index)
                if self.observation_norm is not None:
                    self.observation_norm.update(window)
                fingerprint.update(window.get(self._observation_key))
                self._log(metrics, windows_before + index)
                result.metrics.append(metrics)
                if self.record_parameters is not None:
                    result.parameters.append(self.record_parameters(self))
                done = index + 1
                last = done == len(windows) + start_window
                if self.checkpoint_path is not None and (done % self.checkpoint_every == 0 or last):
                    steps = min(done * self.window_length, total)
                    self._save_checkpoint(done, steps, particles, result, setup, fingerprint)
                if stop_after is not None and offset + 1 >= stop_after:
                    break
        result.particles = particles
        result.wall_time = time.perf_counter() - started
        return result

    @property
    def _observation_key(self) -> str:
        return self.particle_filter.observation_key

    def setup(self, stream: TensorDictBase) -> dict[str, Any]:
        """The set-up a run over ``stream`` checkpoints, and a resume must match.

        Plain values: the method and its settings, the stream's shape (streams, observation
        dimension and dtype, ground truth or not), the filter's particles, state dimension and
        structure (each state-dict entry's shape and dtype), the plug-ins' types and the
        entries of their ``setup()``.

        Raises:
            ValueError: a plug-in's set-up names an entry the set-up already has.

        >>> from oldpf_td.modules.nfdpf import nf_dpf
        >>> from oldpf_td.modules.priors import GaussianPrior
        >>> pf = nf_dpf(2, 2, GaussianPrior(torch.zeros(2), torch.eye(2)), num_particles=8, hidden=(4,))
        >>> stream = TensorDict({"observation": torch.zeros(3, 20, 2)}, [3, 20])
        >>> setup = OnlineLearner(pf, "pretrained").setup(stream)
        >>> setup["window_length"], setup["streams"], setup["particles"], setup["obs_dim"]
        (10, 3, 8, 2)
        """
        if self._observation_key not in stream.keys():
            raise KeyError(f"stream: missing key {self._observation_key!r}")
        observation = stream.get(self._observation_key)
        setup = {
            "method": self.method,
            "window_length": self.window_length,
            "steps_per_window": self.steps_per_window,
            "streams": stream.batch_size[0],
            "particles": self.particle_filter.num_particles,
            "state_dim": self.particle_filter.state_dim,
            "obs_dim": observation.shape[-1],
            "observation dtype": str(observation.dtype),
            "ground truth ('state')": "state" in stream.keys(),
            "ensemble_size": self.ensemble_size,
            "grad_clip": self.grad_clip,
            "observation_norm": self.observation_norm is not None,
            "elbo_options": dict(sorted(self.elbo_options.items())),
            "loss_options": {k: _plain(v) for k, v in sorted(self.loss_options.items())},
            "optimizer": None if self.optimizer is None else type(self.optimizer).__name__,
            "filter structure": module_structure(self.particle_filter),
            "plugins": [type(plugin).__name__ for plugin in self.plugins],
        }
        if self.lr_scheduler is not None:  # absent otherwise: the checkpoints of before still match
            setup["lr_scheduler"] = type(self.lr_scheduler).__name__
            setup["scheduler_interval"] = self.scheduler_interval
        for plugin in self._plugins_with("setup"):
            for key, value in plugin.setup().items():
                if key in setup:
                    raise ValueError(
                        f"plug-in {type(plugin).__name__}: its set-up entry {key!r} is already in the "
                        "learner's set-up (the learner's own, or another plug-in's)"
                    )
                setup[key] = value
        return setup

    def _process(
        self, window: TensorDictBase, particles: TensorDictBase | None, result: OnlineResult, index: int
    ) -> tuple[TensorDictBase, dict[str, float]]:
        tic = time.perf_counter()
        grad_norm = torch.zeros(())
        if not self.spec.learns_from_window:  # the window's pass only records
            with torch.no_grad():
                out = self.loss_module(carrying(window, particles))
        if self.spec.learns:
            for plugin in self._plugins_with("before_window"):
                plugin.before_window(self, window, particles, index)
            learned, grad_norm = self._learn(window, particles, index)
            out = out if learned is None else learned
        guard_finite(out["estimate"], "state estimate", f"window {index} ({self.method})")
        window_evidence = out["log_evidence"].sum(-1)
        result.evidence[:, index] = window_evidence.to(result.evidence.device)
        metrics = {
            "ess": out["ess_mean"].item(),
            "resampling_rate": out["resampling_rate"].item(),
            "log_evidence": window_evidence.mean().item(),
            "loss": total_loss(out).item(),
            "grad_norm": float(grad_norm),
        }
        for plugin in self._plugins_with("metrics"):
            metrics.update(plugin.metrics(self, index))
        if "state" in window.keys():
            err = step_errors(out["estimate"], window.get("state"))
            start = index * self.window_length
            result.errors[:, start : start + err.shape[1]] = err
            metrics["rmse"] = err.mean().item()
        metrics["wall_time"] = time.perf_counter() - tic
        return out["particles"], metrics

    def _learn(
        self, window: TensorDictBase, particles: TensorDictBase | None, index: int
    ) -> tuple[TensorDict | None, torch.Tensor]:
        """``steps_per_window`` optimiser steps; the first pass's output (``None`` for
        ``replay``, whose window pass does not learn) and gradient norm."""
        assert self.optimizer is not None
        first, first_grad_norm = None, None
        where = f"window {index} ({self.method})"
        adding, acting = self._plugins_with("extra_loss"), self._plugins_with("after_step")
        for step in range(self.steps_per_window):
            self.optimizer.zero_grad(set_to_none=True)
            loss = torch.zeros(())
            if self.spec.learns_from_window:
                out = self.loss_module(carrying(window, particles))
                loss = total_loss(out)
                guard_finite(loss.detach(), "loss", where)
                if step == 0:
                    first = self._review(window, particles, out, index)
            for plugin in adding:
                extra = plugin.extra_loss(self, where)
                if extra is not None:
                    loss = loss + extra
            loss.backward()
            grad_norm = clip_gradients(self.parameters, self.grad_clip, self.ensemble_size)
            guard_finite(grad_norm, "gradient norm", where)
            self.optimizer.step()
            if self.lr_scheduler is not None and self.scheduler_interval == "step":
                self.lr_scheduler.step()
            for plugin in acting:
                plugin.after_step(self, index)
            if first_grad_norm is None:
                first_grad_norm = grad_norm
        assert first_grad_norm is not None
        return first, first_grad_norm

    def _review(
        self, window: TensorDictBase, particles: TensorDictBase | None, out: TensorDictBase, index: int
    ) -> TensorDictBase:
        """The window's output to record: the learning pass's, or a reviewing plug-in's."""
        for plugin in self._plugins_with("review"):
            replacement = plugin.review(self, window, particles, out, index)
            if replacement is not None:
                out = replacement
        return out

    def _log(self, metrics: dict[str, float], index: int) -> None:
        if self.logger is None:
            return
        for name, value in metrics.items():
            if math.isfinite(value):
                self.logger.log_scalar(f"{self.prefix}/{name}", value, step=index)

    def _save_checkpoint(
        self,
        windows_done: int,
        steps_done: int,
        particles: TensorDictBase,
        result: OnlineResult,
        setup: dict[str, Any],
        fingerprint: StreamFingerprint,
    ) -> None:
        assert self.checkpoint_path is not None
        errors = result.errors[:, :steps_done].clone() if result.errors.dim() == 2 else result.errors
        state = {
            "windows_done": windows_done,
            "steps_done": steps_done,
            "setup": setup,
            "stream_sha256": fingerprint.hexdigest(),
            "model": self.particle_filter.state_dict(),
            "optimizer": None if self.optimizer is None else self.optimizer.state_dict(),
            "particles": particles.to_dict(),
            "rng": torch.get_rng_state(),
            "cuda_rng": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
            "errors": errors,  # the steps done only: a longer stream continues them
            "evidence": result.evidence[:, :windows_done].clone(),
            "metrics": result.metrics,
            "parameters": result.parameters,
            "observation_norm": None if self.observation_norm is None else self.observation_norm.state_dict(),
            "plugins": [
                plugin.state_dict() if callable(getattr(plugin, "state_dict", None)) else None
                for plugin in self.plugins
            ],
        }
        if self.lr_scheduler is not None:
            state["lr_scheduler"] = self.lr_scheduler.state_dict()
        write_checkpoint(self.checkpoint_path, state)

    def _resume(
        self,
        stream: TensorDictBase,
        setup: dict[str, Any],
        fingerprint: StreamFingerprint,
        result: OnlineResult,
    ) -> tuple[int, TensorDictBase]:
        """Check the checkpoint against this set-up and stream, then load it."""
        assert self.checkpoint_path is not None
        state = read_checkpoint(self.checkpoint_path)
        problems = setup_differences(state["setup"], setup)
        if not any(p.startswith(("window_length:", "streams:")) for p in problems):
            problems += self._stream_differences(stream, state, fingerprint)
        if problems:
            raise SetupMismatchError(
                f"checkpoint {self.checkpoint_path} was saved with another set-up or stream; nothing "
                "was loaded from it:\n  " + "\n  ".join(problems)
            )
        return self._restore(state, result)

    def _stream_differences(
        self, stream: TensorDictBase, state: dict[str, Any], fingerprint: StreamFingerprint
    ) -> list[str]:
        """Whether ``stream`` starts with the steps the checkpoint consumed (fed to ``fingerprint``)."""
        total, length = stream.batch_size[1], self.window_length
        done, steps = int(state["windows_done"]), int(state["steps_done"])
        if total < steps:
            return [f"stream steps: saved {steps} consumed, given {total} (fewer than the checkpoint saw)"]
        if steps < done * length and total > steps:
            return [
                f"stream steps: saved {steps} consumed, ending on a shorter last window ({steps % length} of "
                f"{length} steps), given {total}: a longer stream cannot continue that window as the "
                "uninterrupted run would; follow a growing stream in whole windows"
            ]
        for window in RollingWindows(stream[:, :steps], length):
            fingerprint.update(window.get(self._observation_key))
        saved, given = state["stream_sha256"], fingerprint.hexdigest()
        if saved == given:
            return []
        return [
            f"stream (sha256 of the observations of the {done} windows done): saved {saved[:16]}..., "
            f"given {given[:16]}... (another stream, or another start of it)"
        ]

    def _restore(self, state: dict[str, Any], result: OnlineResult) -> tuple[int, TensorDictBase]:
        self.particle_filter.load_state_dict(state["model"])
        if self.optimizer is not None:
            self.optimizer.load_state_dict(state["optimizer"])
        if self.lr_scheduler is not None:  # the set-up names it, so the checkpoint has its state
            self.lr_scheduler.load_state_dict(state["lr_scheduler"])
        torch.set_rng_state(state["rng"])
        if state.get("cuda_rng") is not None:
            torch.cuda.set_rng_state_all(state["cuda_rng"])
        if self.observation_norm is not None:
            self.observation_norm.load_state_dict(state["observation_norm"])
        for plugin, saved in zip(self.plugins, state["plugins"], strict=True):  # the set-up names them
            if saved is not None:
                plugin.load_state_dict(saved)
        done, steps = int(state["windows_done"]), int(state["steps_done"])
        if result.errors.dim() == 2:
            result.errors[:, :steps].copy_(state["errors"])
        result.evidence[:, :done].copy_(state["evidence"])
        result.metrics.extend(state["metrics"])
        if self.record_parameters is not None:
            result.parameters.extend(state.get("parameters", []))  # none in a checkpoint of before
        particles = state["particles"]
        return done, TensorDict(particles, batch_size=particles["x"].shape[:2])


def _method_spec(method: str | Method, loss_module: torch.nn.Module | None) -> Method:
    """The registered method, or, with a loss module of the user's, a learning method of that name."""
    if loss_module is None:
        return get_method(method)
    if isinstance(method, Method):
        raise ValueError("give a Method or a loss_module, not both")
    return Method(str(method), make_loss=lambda *_: loss_module)


#: When :class:`OnlineLearner`'s ``lr_scheduler`` steps.
SCHEDULER_INTERVALS = ("step", "pass")


def _check_scheduler(
    scheduler: torch.optim.lr_scheduler.LRScheduler | None,
    optimizer: torch.optim.Optimizer | None,
    interval: str,
) -> None:
    """Refuse an unknown interval, and a scheduler of another optimiser or one that needs a metric."""
    _check_interval(interval)
    if scheduler is None:
        return
    if isinstance(scheduler, torch.optim.lr_scheduler.ReduceLROnPlateau):
        raise ValueError(
            "lr_scheduler: ReduceLROnPlateau steps on a metric; give a scheduler whose step() takes none"
        )
    if optimizer is None or getattr(scheduler, "optimizer", None) is not optimizer:
        raise ValueError("lr_scheduler: expected a scheduler of the learner's optimizer")


def _check_interval(interval: str) -> None:
    """Refuse a ``scheduler_interval`` other than :data:`SCHEDULER_INTERVALS`."""
    if interval not in SCHEDULER_INTERVALS:
        raise ValueError(
            f"scheduler_interval: expected one of {', '.join(map(repr, SCHEDULER_INTERVALS))}, "
            f"got {interval!r}"
        )


def _parameter_recorder(
    particle_filter: ParticleFilter,
    record: Sequence[str] | Callable[[OnlineLearner], Mapping[str, torch.Tensor]] | None,
) -> Callable[[OnlineLearner], dict[str, torch.Tensor]] | None:
    """``record_parameters`` as a function of the learner returning detached CPU copies."""
    if record is None:
        return None
    if callable(record):
        chosen = record
    else:
        if isinstance(record, str):
            raise ValueError(
                f"record_parameters: expected a list of parameter names, got the string {record!r}"
            )
        named = dict(particle_filter.named_parameters())
        unknown = [name for name in record if name not in named]
        if unknown or not record:
            raise ValueError(
                f"record_parameters: {'unknown names ' + str(unknown) if unknown else 'no names given'}; "
                f"the filter's parameters: {sorted(named)}"
            )
        names = list(record)

        def chosen(learner: OnlineLearner) -> dict[str, torch.Tensor]:
            return {name: named[name] for name in names}

    def copies(learner: OnlineLearner) -> dict[str, torch.Tensor]:
        values = chosen(learner)
        for name, value in values.items():
            if not isinstance(value, torch.Tensor):
                raise ValueError(
                    f"record_parameters: {name!r} recorded a {type(value).__name__}, not a tensor"
                )
        return {name: value.detach().to("cpu", copy=True) for name, value in values.items()}

    return copies


def _plain(value: Any) -> Any:
    """A set-up value as plain data (a tensor as its list of numbers)."""
    return value.tolist() if isinstance(value, torch.Tensor) else value


def _progress(windows: RollingWindows, enabled: bool, name: str):
    if not enabled:
        return windows
    from tqdm.auto import tqdm

    return tqdm(windows, total=len(windows), desc=name, unit="window", leave=False)
