"""The online filtering ELBO of OL-DPF as a torchrl ``LossModule``."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs.utils import ExplorationType
from torchrl.objectives import LossModule

from oldpf_td.checks import check_integer, require_method
from oldpf_td.modules.components import Propose
from oldpf_td.modules.filter import ParticleFilter
from oldpf_td.modules.gradients import FILTER_MODES, resampling_gradient_mode
from oldpf_td.modules.paris import (
    BACKWARD_SAMPLERS,
    DEFAULT_BACKWARD_DRAWS,
    PARIS_SCORED_LEAVES,
    smoothed_score_surrogate,
    with_backward_smoothing,
)
from oldpf_td.modules.recursive_score import SCORED_LEAVES, ParameterLayout, attach_score, inject_score
from oldpf_td.modules.resampling import ANCESTOR_LOG_PROB_KEY, Resampler, transport_resampler
from oldpf_td.objectives.common import carried_particles, run_window, window_diagnostics

__all__ = ["RESAMPLING_GRADIENTS", "SCORE_BASELINES", "OnlineELBOLoss", "score_function_term"]

#: How the gradient treats resampling: ``values`` (through the resampled particle values
#: only, as in the paper), ``score`` (plus a score-function term for the ancestor draws),
#: ``stop_gradient`` (Scibior and Wood's estimator), ``marginal`` (Poyiadjis, Doucet and
#: Singh's O(N^2) estimator, truncated at the window), ``recursive`` (the same with the score
#: carried across windows) or ``paris`` (the score by PaRIS online smoothing, carried across
#: windows); see :mod:`oldpf_td.modules.gradients`, :mod:`oldpf_td.modules.recursive_score` and
#: :mod:`oldpf_td.modules.paris`.
RESAMPLING_GRADIENTS = ("values", "score", "stop_gradient", "marginal", "recursive", "paris")
#: The gradients that read the cloud's exact weights (no soft resampling).
_MARGINAL_GRADIENTS = ("marginal", "recursive", "paris")
#: The gradients that carry a score across windows.
_CARRIED_GRADIENTS = ("recursive", "paris")
#: Baselines of the score-function term.
SCORE_BASELINES = ("none", "leave_one_out")


def score_function_term(
    log_evidence: torch.Tensor,
    ancestor_log_prob: torch.Tensor,
    members: int = 1,
    baseline: str = "none",
    horizon: int | None = None,
) -> torch.Tensor:
    """The score-function (REINFORCE) term of the resampling steps, per stream ``(B,)``.

    The ancestors drawn at step ``t`` change only the later increments
    ``log_evidence[:, s]``, ``s > t``. The term is
    ``sum_t (R_t - b_t) * (l_t - stop_grad(l_t))`` with ``l_t = ancestor_log_prob[:, t]``
    and the reward ``R_t = sum_{s=t+1}^{t+horizon} log_evidence[:, s]`` (detached; within
    the window, so the effect on later windows is truncated). Its value is exactly zero;
    its gradient, added to the reparameterised one, makes the ELBO's gradient unbiased
    for the draws inside the window (``horizon=None``).

    Args:
        log_evidence: ``(B, L)`` per-step ELBO increments.
        ancestor_log_prob: ``(B, L)`` log-probability of the ancestors drawn at each step.
        members: ensemble members ``E``; rows ``[k B/E, (k+1) B/E)`` belong to member ``k``.
        baseline: ``none``, or ``leave_one_out``: ``b_t`` is the mean reward of the
            member's other streams (at least two streams per member).
        horizon: the number of later increments in the reward (``None``: all of the window).

    >>> ev = torch.tensor([[1.0, 2.0, 3.0]])
    >>> lp = torch.tensor([[0.5, 0.5, 0.5]], requires_grad=True)
    >>> term = score_function_term(ev, lp)
    >>> term.tolist(), torch.autograd.grad(term.sum(), lp)[0].tolist()
    ([0.0], [[5.0, 3.0, 0.0]])
    """
    if baseline not in SCORE_BASELINES:
        raise ValueError(f"unknown score baseline {baseline!r}; known: {list(SCORE_BASELINES)}")
    if ancestor_log_prob.shape != log_evidence.shape:
        raise ValueError(
            f"{ANCESTOR_LOG_PROB_KEY!r}: expected shape {tuple(log_evidence.shape)} (as 'log_evidence'), "
            f"got {tuple(ancestor_log_prob.shape)}"
        )
    if horizon is not None:
        check_integer("horizon", horizon, 1)
    length = log_evidence.shape[1]
    cumulative = log_evidence.detach().cumsum(-1)
    steps = torch.arange(length, device=log_evidence.device)
    end = torch.full_like(steps, length - 1) if horizon is None else (steps + horizon).clamp(max=length - 1)
    reward = cumulative[:, end] - cumulative
    if baseline == "leave_one_out":
        reward = reward - _leave_one_out_mean(reward, members)
    return (reward * (ancestor_log_prob - ancestor_log_prob.detach())).sum(-1)


def _leave_one_out_mean(values: torch.Tensor, members: int) -> torch.Tensor:
    per_member = values.shape[0] // members
    if per_member < 2:
        raise ValueError(
            f"score baseline 'leave_one_out' needs at least 2 streams per ensemble member, got {per_member}"
        )
    grouped = values.reshape(members, per_member, -1)
    others = (grouped.sum(1, keepdim=True) - grouped) / (per_member - 1)
    return others.reshape_as(values)


class OnlineELBOLoss(LossModule):
    """Minus the filtering ELBO of one window (the paper's Eq. (loss)).

    ``loss_elbo = -(1/B) sum_b sum_t log( sum_i w_t^i / sum_j w~_{t-1}^j )``,
    computed by running the filter with gradients over the window from the
    carried particle state. Ground truth is never read.

    With an ensemble of ``E`` independent filters (``ensemble_size``), the mean
    over streams is taken within each member and the members' losses are
    summed, so one optimiser step updates each member as its own run would.

    The paper's gradient flows through the resampled particle values only
    (``resampling_gradient="values"``); it misses how the drawn ancestors depend on
    the weights, so it is biased. ``"score"`` adds the score-function term of
    :func:`score_function_term` (the filter's resampler must record the ancestors'
    log-probability: ``Resampler("multinomial", record_ancestor_log_prob=True)``);
    the loss value is unchanged, only its gradient. ``"stop_gradient"`` and ``"marginal"``
    run the window in that mode of :mod:`oldpf_td.modules.gradients`: the Fisher identity's
    estimate of the log-evidence's gradient (through the ancestral paths, or through the
    marginal mixture at O(N^2) a step), consistent for the model's parameters; the proposal
    gets no gradient from them, since the likelihood does not depend on it. ``"recursive"``
    is ``"marginal"`` with the score carried across windows (recursive maximum likelihood, see
    :mod:`oldpf_td.modules.recursive_score`): the carried particles hold ``d log W / d theta``
    ``(B, N, P)`` (leaves ``score_log_weight`` and ``score_cloud_log_weight``, checkpointed with
    them), given back to their log-weights as a gradient at the window's start, so the summed
    window gradients estimate the score of the whole history, not of the window given the
    cloud. It costs a Jacobian of the final log-weights in the ``P`` learnable parameters (per
    member) each window, and carries ``2 B N P`` floats beside the particles; a learnable
    prior's own score is not included (the particles from the prior start with a zero score).
    ``"paris"`` estimates the same score by online smoothing (Olsson and Westerborn, 2017; see
    :mod:`oldpf_td.modules.paris`): per particle, a statistic updated from ``backward_draws``
    draws of the backward kernel, whose gradient is the particle's smoothed score; its Jacobian
    is carried as ``score_paris_statistic`` and ``score_cloud_paris_statistic`` ``(B, N, P)``.
    Same forward values for every choice; the same random draws for every choice but
    ``paris``, which draws the backward indices too.

    Args:
        particle_filter: the filter whose parameters are learned.
        ensemble_size: number of independent members ``E`` (``None``: one).
        resampling_gradient: one of :data:`RESAMPLING_GRADIENTS` (``values``, ``score``,
            ``stop_gradient``, ``marginal``, ``recursive``, ``paris``; see above).
            ``stop_gradient``, ``marginal``, ``recursive`` and ``paris`` need the dynamics'
            ``log_prob`` (and ``marginal`` and ``recursive`` with a proposal the proposal's): a
            model without it is refused here, by name, as are soft resampling and transport
            resamplers (no ancestor indices). ``marginal``, ``recursive`` and ``paris`` run the
            filter's generic TensorDict step, not the fused one (their per-particle records
            travel in the particle TensorDict): more overhead a step at small sizes, the same
            values (``docs/layout.md``, changing what a filter step does).
        score_baseline: the score term's baseline (``none`` or ``leave_one_out``).
        score_horizon: later steps in the score term's reward (``None``: the window).
        backward_draws: ``paris`` only: ``K >= 1`` backward draws per particle and step
            (``None``: :data:`~oldpf_td.modules.paris.DEFAULT_BACKWARD_DRAWS`).
        backward_sampler: ``paris`` only: how they are drawn, one of
            :data:`~oldpf_td.modules.paris.BACKWARD_SAMPLERS` (``None``: ``auto``, the
            accept-reject sampler where the dynamics have ``max_log_prob``, else the exact
            O(N^2) kernel).

    Raises:
        ValueError: an unknown ``resampling_gradient`` or ``score_baseline``, a bad
            ``score_horizon``, ``backward_draws`` or ``backward_sampler`` with another gradient
            than ``paris``, ``backward_draws`` below 1, an unknown ``backward_sampler``, a
            resampler the gradient cannot differentiate, or (``recursive`` and ``paris`` with
            ``ensemble_size``) a learnable parameter not stacked per member.
        TypeError: a gradient whose densities a model of the filter lacks.

    Returns (from ``forward``):
        A TensorDict (batch ``[]``) with ``loss_elbo``, ``elbo`` (per stream mean,
        detached), ``ess_mean``, ``resampling_rate``, ``degenerate_steps``, the
        window's detached ``estimate`` ``(B, L, d_x)`` and ``log_evidence``
        ``(B, L)``, and the final ``particles`` (detached, batch ``[B, N]``).

    >>> import torch
    >>> from oldpf_td.modules.linear_gaussian import random_walk_dynamics, identity_measurement
    >>> from oldpf_td.modules.priors import GaussianPrior
    >>> from oldpf_td.modules.filter import build_filter
    >>> pf = build_filter(dynamics=random_walk_dynamics(2), measurement=identity_measurement(2),
    ...                   prior=GaussianPrior(torch.zeros(2), torch.eye(2)), num_particles=10)
    >>> loss = OnlineELBOLoss(pf)
    >>> out = loss(TensorDict({"observation": torch.randn(3, 5, 2)}, [3, 5]))
    >>> out["loss_elbo"].shape, out["particles"].batch_size
    (torch.Size([]), torch.Size([3, 10]))

    The recursive score carries ``d log W / d theta`` with the particles (here ``P = 0``: the
    random walk learns nothing):

    >>> recursive = OnlineELBOLoss(pf, resampling_gradient="recursive")
    >>> out = recursive(TensorDict({"observation": torch.randn(3, 5, 2)}, [3, 5]))
    >>> out["particles", "score_log_weight"].shape
    torch.Size([3, 10, 0])

    ``paris`` carries the score of each particle's statistic instead:

    >>> paris = OnlineELBOLoss(pf, resampling_gradient="paris", backward_draws=3)
    >>> out = paris(TensorDict({"observation": torch.randn(3, 5, 2)}, [3, 5]))
    >>> out["particles", "score_paris_statistic"].shape
    torch.Size([3, 10, 0])
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable keys: ``observation`` (read from the window) and ``particles`` (the
        window's keyed particle state, read at its first step where the window has one)."""

        observation: str = "observation"
        particles: str = "particles"

    default_keys = _AcceptedKeys
    deterministic_sampling_mode = ExplorationType.RANDOM

    def __init__(
        self,
        particle_filter: ParticleFilter,
        ensemble_size: int | None = None,
        resampling_gradient: str = "values",
        score_baseline: str = "none",
        score_horizon: int | None = None,
        backward_draws: int | None = None,
        backward_sampler: str | None = None,
    ) -> None:
        super().__init__()
        if resampling_gradient not in RESAMPLING_GRADIENTS:
            raise ValueError(
                f"unknown resampling_gradient {resampling_gradient!r}; known: {list(RESAMPLING_GRADIENTS)}"
            )
        transport = transport_resampler(particle_filter)
        if resampling_gradient != "values" and transport is not None:
            raise ValueError(
                f"resampling_gradient={resampling_gradient!r} needs ancestor indices; the filter's "
                f"{transport!r} resampler transports the cloud (use 'values')"
            )
        if score_baseline not in SCORE_BASELINES:
            raise ValueError(f"unknown score_baseline {score_baseline!r}; known: {list(SCORE_BASELINES)}")
        if score_horizon is not None:
            check_integer("score_horizon", score_horizon, 1)
        for name, value in (("backward_draws", backward_draws), ("backward_sampler", backward_sampler)):
            if value is not None and resampling_gradient != "paris":
                raise ValueError(
                    f"{name}={value!r} is an option of resampling_gradient='paris', "
                    f"not {resampling_gradient!r}"
                )
        if backward_draws is not None:
            check_integer("backward_draws", backward_draws, 1)
        if backward_sampler is not None and backward_sampler not in BACKWARD_SAMPLERS:
            raise ValueError(
                f"backward_sampler: expected one of {list(BACKWARD_SAMPLERS)}, got {backward_sampler!r}"
            )
        self.backward_draws = DEFAULT_BACKWARD_DRAWS if backward_draws is None else backward_draws
        self.backward_sampler = backward_sampler or "auto"
        _check_densities(particle_filter, resampling_gradient)
        _check_soft_resampling(particle_filter, resampling_gradient)
        self.particle_filter = particle_filter
        self.ensemble_size = ensemble_size
        self.resampling_gradient = resampling_gradient
        self.score_baseline, self.score_horizon = score_baseline, score_horizon
        if resampling_gradient in _CARRIED_GRADIENTS:
            self._parameter_layout()  # refuses, by name, a parameter shared by ensemble members

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def forward(
        self,
        tensordict: TensorDictBase,
        particles: TensorDictBase | None = None,
        *,
        generator: torch.Generator | None = None,
    ) -> TensorDict:
        """Run the window and return the loss, diagnostics and the carried particles.

        Args:
            tensordict: the window, batch ``[B, L]``, with the observations and, optionally,
                the cloud it starts from as a keyed state under ``"particles"``
                (:func:`~oldpf_td.modules.particle_state.with_particles`).
            particles: the carried cloud, batch ``[B, N]``, for a window without a keyed state
                (``None`` and no keyed state: drawn from the prior).
            generator: where the filter's random draws come from, advanced by the call, as in
                :meth:`~oldpf_td.modules.filter.ParticleFilter.forward` (``None``: torch's
                default generator). Two calls with equally seeded generators give the same
                loss and gradient, to the bit.
        """
        particles = carried_particles(tensordict, particles, self.tensor_keys.particles)
        gradient = self.resampling_gradient
        mode = "marginal" if gradient == "recursive" else gradient if gradient in FILTER_MODES else "values"
        layout = self._parameter_layout() if gradient in _CARRIED_GRADIENTS else None
        leaves = PARIS_SCORED_LEAVES if gradient == "paris" else SCORED_LEAVES
        if layout is not None and particles is not None:
            particles = inject_score(particles, layout, leaves)
        particle_filter = self.particle_filter
        if gradient == "paris":
            particle_filter = with_backward_smoothing(
                particle_filter, self.backward_draws, self.backward_sampler
            )
        with resampling_gradient_mode(mode):
            outputs, final = run_window(
                particle_filter,
                tensordict,
                self.tensor_keys.observation,
                particles,
                self._conditioning_labels(tensordict),
                generator,
            )
        log_evidence = outputs.get("log_evidence")
        per_stream = log_evidence.sum(-1)
        members = self.ensemble_size or 1
        objective = per_stream
        if self.resampling_gradient == "score":
            objective = per_stream + self._score_term(outputs, members)
        if self.resampling_gradient == "paris":
            start = 0.0 if particles is None else smoothed_score_surrogate(particles)
            increment = smoothed_score_surrogate(final) - start
            objective = per_stream.detach() + increment - increment.detach()
        loss = -objective.sum() / (per_stream.shape[0] / members)
        carried = final.detach()
        if layout is not None:
            carried = attach_score(carried, final, layout, leaves)
        if gradient == "paris":  # the statistic's value is never read, only its carried score
            for key in PARIS_SCORED_LEAVES:
                if key in carried.keys():
                    carried.set(key, torch.zeros_like(carried.get(key)))
        return TensorDict(
            {
                "loss_elbo": loss,
                **self._extra_losses(tensordict, outputs, members),
                "elbo": per_stream.detach().mean(),
                **window_diagnostics(outputs),
                "estimate": outputs.get("estimate").detach(),
                "log_evidence": log_evidence.detach(),
                "particles": carried,
            },
            batch_size=[],
        )

    def _parameter_layout(self) -> ParameterLayout:
        """The filter's learnable parameters, one ``P``-vector per member (``recursive``, ``paris``)."""
        return ParameterLayout(self.particle_filter.named_parameters(), self.ensemble_size)

    def _conditioning_labels(self, tensordict: TensorDictBase) -> torch.Tensor | None:
        """Labels the filter's cloud is conditioned on (none here; see
        :class:`~oldpf_td.objectives.SemiSupervisedLoss`'s ``assimilate``)."""
        return None

    def _extra_losses(
        self, tensordict: TensorDictBase, outputs: TensorDictBase, members: int
    ) -> dict[str, torch.Tensor]:
        """Further ``loss_*`` terms on the same filter pass (none here; see
        :class:`~oldpf_td.objectives.SemiSupervisedLoss`)."""
        return {}

    def _score_term(self, outputs: TensorDictBase, members: int) -> torch.Tensor:
        if ANCESTOR_LOG_PROB_KEY not in outputs.keys():
            raise ValueError(
                f"resampling_gradient='score' needs the filter outputs' {ANCESTOR_LOG_PROB_KEY!r}: build the "
                "filter's resampler as Resampler('multinomial', record_ancestor_log_prob=True)"
            )
        return score_function_term(
            outputs.get("log_evidence"),
            outputs.get(ANCESTOR_LOG_PROB_KEY),
            members,
            self.score_baseline,
            self.score_horizon,
        )


def _check_densities(particle_filter: ParticleFilter, resampling_gradient: str) -> None:
    """A ``TypeError`` naming the model when ``resampling_gradient`` needs a density it lacks."""
    if resampling_gradient not in ("stop_gradient", *_MARGINAL_GRADIENTS):
        return
    step = getattr(particle_filter, "step", None)
    propose = next((m for m in step.modules() if isinstance(m, Propose)), None) if step is not None else None
    if propose is None:
        return
    why = f"resampling_gradient={resampling_gradient!r}"
    require_method(propose.dynamics, "log_prob", "dynamics", why)
    if resampling_gradient in ("marginal", "recursive") and propose.proposal is not None:
        require_method(propose.proposal, "log_prob", "proposal", why)


def _check_soft_resampling(particle_filter: ParticleFilter, resampling_gradient: str) -> None:
    """A ``ValueError`` when a marginal gradient meets soft resampling (its mixture needs the
    cloud's exact weights)."""
    if resampling_gradient not in _MARGINAL_GRADIENTS:
        return
    for part in particle_filter.modules():
        if isinstance(part, Resampler) and part.soft_alpha is not None:
            raise ValueError(
                f"resampling_gradient={resampling_gradient!r} does not support soft resampling "
                f"(the filter's resampler has soft_alpha={part.soft_alpha}); use soft_alpha=None"
            )
