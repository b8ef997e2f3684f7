"""The fused filter step: the standard step's modules run on plain tensors, over a whole window.

:func:`~oldpf_td.modules.filter.build_filter` composes its step from the library's own modules
(:class:`~oldpf_td.modules.components.Propose`, ``TransitionDensity``, ``Likelihood``, ``Weigh``,
``Estimate``, :class:`~oldpf_td.modules.resampling.Resampler`). At a few streams the step's
cost is then mostly per-operation overhead around the arithmetic: TensorDict reads and writes,
module dispatch, checks. :func:`fuse` recognises that composition and returns a
:class:`FusedStep`, a loop over the window's steps that calls the very functions the modules
call (the models' ``sample`` and ``log_prob``, :func:`~oldpf_td.modules.components.weigh`,
:func:`~oldpf_td.modules.components.weighted_mean`,
:meth:`~oldpf_td.modules.resampling.Resampler.draw` and its scheme), in the same order, on the same
tensors, with no TensorDict inside the loop: the same random draws, outputs equal to the bit and
the same gradients as the generic step (``tests/test_fused_step.py``).

A plain ``TensorDictSequential`` of the library's modules (the README's composition) runs
fused as :func:`~oldpf_td.modules.filter.build_filter`'s ``FilterStep`` does. Anything else
runs the generic step, and :class:`~oldpf_td.modules.filter.ParticleFilter` warns once why: a
step that is not a ``TensorDictSequential`` (or a ``FilterStep``)
of exactly those module types with their default keys, hooks on the step or its modules (or
global module hooks), tensordict's ``skip_existing``, the ``marginal`` resampling gradient (its
cloud leaves live in the particle TensorDict), a resampler that transports the cloud (``ot``:
the fused step gathers ancestor indices), carried particles with leaves besides ``x`` and
``log_weight``, and outputs that the step does not write. :func:`fuse` returns the reason then. The
gradients that keep their cloud (``marginal``, ``paris``) run the generic step by design and
are not warned about.
"""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictSequential, skip_existing
from torch import nn
from torch.nn.modules import module as torch_module

from oldpf_td.modules.components import (
    Estimate,
    Likelihood,
    Propose,
    TransitionDensity,
    Weigh,
    condition_on_label,
    weigh,
    weighted_mean,
)
from oldpf_td.modules.gradients import CLOUD_KEEPING_MODES, current_mode
from oldpf_td.modules.resampling import ANCESTOR_LOG_PROB_KEY, Resampler, gather_leaf

__all__ = ["RECOMPILE_LIMIT", "FusedStep", "Labels", "compiled_steps", "fuse", "recompile_limit"]

_HOOKS = ("_forward_hooks", "_forward_pre_hooks", "_backward_hooks", "_backward_pre_hooks")
_GLOBAL_HOOKS = (
    "_global_forward_hooks",
    "_global_forward_pre_hooks",
    "_global_backward_hooks",
    "_global_backward_pre_hooks",
)
_DEFAULT_KEYS: dict[type, dict[str, object]] = {}
#: Graphs a compiled function of the library keeps (dynamo's ``recompile_limit`` while it runs:
#: its default, 8, is shared by every filter, gradient mode and unrolled length in a process).
RECOMPILE_LIMIT = 64


def _keys(module: nn.Module) -> dict[str, object]:
    """The module's key attributes (``*_key``) and their values."""
    return {name: value for name, value in vars(module).items() if name.endswith("_key")}


def _default_keys(kind: type) -> dict[str, object]:
    """The key attributes of a default-constructed module of type ``kind`` (made once)."""
    if kind not in _DEFAULT_KEYS:
        stand_in = nn.Identity()
        made = {
            Propose: lambda: Propose(None, stand_in),
            TransitionDensity: lambda: TransitionDensity(stand_in),
            Likelihood: lambda: Likelihood(stand_in),
            Weigh: lambda: Weigh(True),
            Estimate: Estimate,
            Resampler: Resampler,
        }[kind]()
        _DEFAULT_KEYS[kind] = _keys(made)
    return _DEFAULT_KEYS[kind]


@dataclass(frozen=True)
class Labels:
    """A window's exact labels, checked: ``values`` ``(B, L, d_x)`` (NaN rows zero-filled), the
    ``(B, L)`` ``mask`` of labelled rows, and ``any_at[t]``, whether step ``t`` has any (read
    once a window, so the step loop does not ask the device)."""

    values: torch.Tensor
    mask: torch.Tensor
    any_at: list[bool]

    def condition(
        self, x: torch.Tensor, log_weight: torch.Tensor, t: int
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The cloud after step ``t`` conditioned on its labels (:func:`condition_on_label`)."""
        if not self.any_at[t]:
            return x, log_weight
        return condition_on_label(x, log_weight, self.values[:, t], self.mask[:, t])


def _after_step(
    t: int,
    x: torch.Tensor,
    log_weight: torch.Tensor,
    step_outputs: dict[str, torch.Tensor],
    record: Callable[[int, dict[str, torch.Tensor]], None],
    labels: Labels | None,
    record_cloud: Callable[[int, torch.Tensor, torch.Tensor], None] | None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """After step ``t``: record its outputs, condition the cloud on its labels, record the cloud
    the next step starts from; that cloud."""
    record(t, step_outputs)
    if labels is not None:
        x, log_weight = labels.condition(x, log_weight, t)
    if record_cloud is not None:
        record_cloud(t, x, log_weight)
    return x, log_weight


class FusedStep:
    """The standard filter step's modules, run on plain tensors over a window (see :func:`fuse`).

    Args:
        propose: the step's proposal module.
        transition: its transition density module (``None``: a bootstrap filter).
        likelihood: its likelihood module.
        resampler: its resampler.
        mode: the resampling gradient mode in force.
        estimate: compute the weighted-mean estimate (the step has the module and it is recorded).
        ess: compute the ESS where the resampling does not need it (it is recorded).
    """

    def __init__(
        self,
        propose: Propose,
        transition: TransitionDensity | None,
        likelihood: Likelihood,
        resampler: Resampler,
        mode: str,
        estimate: bool,
        ess: bool,
    ) -> None:
        self.propose, self.transition, self.likelihood, self.resampler = (
            propose,
            transition,
            likelihood,
            resampler,
        )
        self.mode, self.estimate, self.ess = mode, estimate, ess
        # Eager, resampling every row to uniform weights (the values mode, no soft resampling):
        # the carried uniform log-weights (the tensor and its version) and, once computed, their
        # normaliser ``(B, 1)``, the same every step of the window, so that :func:`weigh` need
        # not compute it again (``_prev_total``).
        self.uniform_after = (
            mode == "values" and resampler.soft_alpha is None and resampler.ess_threshold >= 1.0
        )
        self._uniform: tuple[torch.Tensor, int] | None = None
        self._uniform_total: torch.Tensor | None = None

    def run(
        self,
        x: torch.Tensor,
        log_weight: torch.Tensor,
        observation: torch.Tensor,
        observed: torch.Tensor | None,
        record: Callable[[int, dict[str, torch.Tensor]], None],
        labels: Labels | None = None,
        compiled: bool = False,
        unroll: int = 1,
        record_cloud: Callable[[int, torch.Tensor, torch.Tensor], None] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Filter the window from the particles ``(x, log_weight)``; return the last ones.

        Args:
            x: the particles ``(B, N, d_x)``.
            log_weight: their normalised log-weights ``(B, N)``.
            observation: ``(B, L, d_y)``, missing rows zero-filled.
            observed: the ``(B, L)`` mask of observed rows, or ``None`` (all observed).
            record: called after each step ``t`` with the step's outputs by key.
            labels: exact labels the cloud is conditioned on after each step's outputs
                (:class:`Labels`), or ``None``.
            compiled: run the steps through :func:`compiled_steps` (``torch.compile``) instead
                of :meth:`advance` on each row in turn.
            record_cloud: called after each step ``t`` with the cloud the next step starts from
                (``t``, its ``x``, its ``log_weight``), or ``None``.
            unroll: with ``compiled``, the steps each compiled call runs (the last call of a
                window runs the rest); with labels or ``record_cloud``, one (the cloud is needed
                between steps).
        """
        if not compiled:
            # Eager: the window's rows as views made in one call each (the same tensors the
            # compiled calls' slices hold), one step a time.
            rows = observation.unbind(1)
            masks = (None,) * len(rows) if observed is None else observed.unbind(1)
            for t, (y, row_observed) in enumerate(zip(rows, masks, strict=True)):
                x, log_weight, step_outputs = self.advance(x, log_weight, y, row_observed)
                x, log_weight = _after_step(t, x, log_weight, step_outputs, record, labels, record_cloud)
            return x, log_weight
        advance_steps = compiled_steps()
        # One step a call where the cloud is needed between steps (labels condition it, or the
        # caller keeps it): the cloud a call ends with is the one it returns.
        block = unroll if labels is None and record_cloud is None else 1
        with recompile_limit():
            for start in range(0, observation.shape[1], block):
                rows = slice(start, start + block)
                x, log_weight, outputs = advance_steps(
                    self, x, log_weight, observation[:, rows], None if observed is None else observed[:, rows]
                )
                for t, step_outputs in enumerate(outputs, start):
                    x, log_weight = _after_step(t, x, log_weight, step_outputs, record, labels, record_cloud)
        return x, log_weight

    def advance_steps(
        self, x: torch.Tensor, log_weight: torch.Tensor, ys: torch.Tensor, observed: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor, list[dict[str, torch.Tensor]]]:
        """:meth:`advance` over each observation row of ``ys`` ``(B, k, d_y)`` in turn (its
        ``(B, k)`` mask ``observed``, or ``None``): the last particles and each step's outputs."""
        outputs = []
        for t in range(ys.shape[1]):
            row_observed = None if observed is None else observed[:, t]
            x, log_weight, step_outputs = self.advance(x, log_weight, ys[:, t], row_observed)
            outputs.append(step_outputs)
        return x, log_weight, outputs

    def advance(
        self, x: torch.Tensor, log_weight: torch.Tensor, y: torch.Tensor, observed: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
        """One step from the particles ``(x, log_weight)`` given the observation row ``y``
        ``(B, d_y)`` and its ``(B,)`` mask ``observed`` (``None``: all observed): the next
        particles and the step's outputs by key."""
        propose, transition, resampler, mode = self.propose, self.transition, self.resampler, self.mode
        candidates, log_q, log_p = propose.draw(x, y, observed, mode)
        if transition is not None:
            log_p = transition.density(candidates, x, mode)
        log_l = self.likelihood.density(y, candidates)
        candidate_log_weight, log_evidence, degenerate = weigh(
            log_weight, log_l, log_p, log_q, observed, mode, self._prev_total(log_weight)
        )
        outputs = {"log_evidence": log_evidence, "degenerate": degenerate}
        if self.estimate:
            outputs["estimate"] = weighted_mean(candidate_log_weight, candidates)
        ess, index, new_log_weight, resampled, ancestor_log_prob = resampler.draw(
            candidate_log_weight, mode, self.ess
        )
        outputs["resampled"] = resampled
        if ess is not None:
            outputs["ess"] = ess
        if ancestor_log_prob is not None:
            outputs[ANCESTOR_LOG_PROB_KEY] = ancestor_log_prob
        if index is None:
            return candidates, candidate_log_weight, outputs
        if self.uniform_after and not torch.compiler.is_compiling():
            self._uniform = (new_log_weight, new_log_weight._version)
        return gather_leaf(candidates, index), new_log_weight, outputs

    def _prev_total(self, log_weight: torch.Tensor) -> torch.Tensor | None:
        """``logsumexp(log_weight, -1, keepdim=True)`` where ``log_weight`` is the uniform
        log-weights the last step resampled to, unchanged since (its normaliser computed at the
        first such step of the window and kept: the same values each step); else ``None``."""
        kept = self._uniform
        if kept is None or kept[0] is not log_weight or log_weight._version != kept[1]:
            return None
        if self._uniform_total is None:
            self._uniform_total = torch.logsumexp(log_weight, -1, keepdim=True)
        return self._uniform_total


def recompile_limit() -> contextlib.AbstractContextManager:
    """Dynamo's ``recompile_limit`` at least :data:`RECOMPILE_LIMIT` inside the block (the
    library's compiled calls run in one); a higher limit already in force is left alone, and
    then the block patches nothing (a loop of compiled calls inside one block pays for one patch).

    >>> import torch._dynamo
    >>> with recompile_limit():
    ...     torch._dynamo.config.recompile_limit >= RECOMPILE_LIMIT
    True
    """
    if torch._dynamo.config.recompile_limit >= RECOMPILE_LIMIT:
        return contextlib.nullcontext()
    return torch._dynamo.config.patch(recompile_limit=RECOMPILE_LIMIT)


@functools.cache
def compiled_steps() -> Callable:
    """:meth:`FusedStep.advance_steps` through ``torch.compile`` (made at the first call, then
    kept): the ``k`` steps of a call unrolled into one graph.

    Inductor with ``fallback_random``: the random draws are eager torch's, from the default
    generator in the same order, so a compiled window draws what an eager one draws; the
    arithmetic is fused into generated kernels, which round differently, so its outputs equal
    the eager step's to float tolerance, not to the bit (and a resampling draw that falls on a
    boundary between two particles may pick the other one). Each new input shape (``k``
    among them), dtype, device, gradient mode or model compiles anew (a graph per case,
    ``dynamic=False``); past :data:`RECOMPILE_LIMIT` cases a new one runs eagerly, with
    dynamo's warning.
    """
    return torch.compile(FusedStep.advance_steps, dynamic=False, options={"fallback_random": True})


def fuse(
    step: nn.Module,
    observation_key: str,
    outputs: Sequence[str] | None,
    all_outputs: Sequence[str],
    particles: TensorDictBase | None,
) -> FusedStep | str:
    """A :class:`FusedStep` equal to ``step``, or why there is none (a sentence).

    Args:
        step: the filter's step.
        observation_key: the key under which the filter feeds the observations to the step.
        outputs: the outputs the filter records (``None``: ``all_outputs``, and the optional
            ones the step writes).
        all_outputs: the outputs a step always writes.
        particles: the carried particle state (``None``: fresh particles from the prior).
    """
    if type(step) is not TensorDictSequential and not getattr(type(step), "calls_as_sequential", False):
        return f"the step is a {type(step).__name__}, not a TensorDictSequential or a FilterStep"
    if step.inplace is not None or step.partial_tolerant or step._select_before_return or skip_existing():
        return "the step is not called in its default configuration"
    container = step.module
    modules = list(container.values() if isinstance(container, nn.ModuleDict) else container)
    kinds = [type(module) for module in modules]
    bootstrap = kinds[:1] == [Propose] and modules[0].proposal is None
    expected = [Propose, *([] if bootstrap else [TransitionDensity]), Likelihood, Weigh]
    has_estimate = Estimate in kinds
    expected += [Estimate] * has_estimate + [Resampler]
    if kinds != expected:
        return "the step's modules are not build_filter's composition of the library's own modules"
    if any(_keys(module) != _default_keys(type(module)) for module in modules):
        return "a module of the step reads or writes other keys than the default ones"
    if modules[0].observation_key != observation_key:
        return f"the step reads the observation under another key than {observation_key!r}"
    weigh_module, resampler = modules[-2 - has_estimate], modules[-1]
    if weigh_module.bootstrap != bootstrap:
        return "the step weighs as a bootstrap filter and proposes otherwise (or the reverse)"
    if any(getattr(torch_module, name) for name in _GLOBAL_HOOKS) or any(
        getattr(module, name) for module in (step, *modules) for name in _HOOKS
    ):
        return "the step or one of its modules has hooks (or global module hooks are set)"
    if resampler.transport is not None:
        name = resampler.scheme_name
        return f"the {name!r} resampler transports the cloud; the fused step gathers ancestors"
    mode = current_mode()
    if mode in CLOUD_KEEPING_MODES:
        return f"the {mode} resampling gradient keeps its cloud in the particle TensorDict"
    if particles is not None and (
        type(particles) is not TensorDict
        or set(particles.keys()) != {"x", "log_weight"}
        or any(type(particles.get(key)) is not torch.Tensor for key in ("x", "log_weight"))
    ):
        return "the carried particles are not a TensorDict of exactly the tensors 'x' and 'log_weight'"
    written = set(all_outputs)
    if not has_estimate:
        written.discard("estimate")
    if resampler.record_ancestor_log_prob:
        written.add(ANCESTOR_LOG_PROB_KEY)
    wanted = set(all_outputs if outputs is None else outputs)
    if not wanted <= written:
        return f"the step does not write the outputs {sorted(wanted - written)}"
    return FusedStep(
        modules[0],
        None if bootstrap else modules[1],
        modules[1 + (not bootstrap)],
        resampler,
        mode,
        estimate=has_estimate and "estimate" in wanted,
        ess="ess" in wanted,
    )
