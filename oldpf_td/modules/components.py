"""The filter's TensorDict modules: propose, weigh, estimate (resample lives in
:mod:`oldpf_td.modules.resampling`).

Each module reads and writes named keys of a root TensorDict of batch ``[B]``
(one row per stream). Particle state is a nested TensorDict of batch
``[B, N]`` with ``"x"`` ``(B, N, d_x)`` and normalised ``"log_weight"`` ``(B, N)``.
Per-particle terms of the current step (``log_proposal``, ``log_transition``,
``log_likelihood``) are ``(B, N)`` entries of the root.

An optional boolean ``"observed"`` ``(B,)`` marks rows with a measurement; the
runner only writes it for windows that contain missing observations, so the
common case pays nothing. Where a row is unobserved the proposal falls back to
the dynamics and the weight increment is zero.

The modules subclass ``TensorDictModuleBase`` and implement ``forward``
directly: at these sizes ``TensorDictModule``'s generic key dispatch costs
about 50 us a call, several times the arithmetic.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from oldpf_td.modules.fastpath import new_particles, set_computed
from oldpf_td.modules.gradients import current_mode, marginal_log_density

__all__ = ["Estimate", "Likelihood", "Propose", "TransitionDensity", "Weigh"]


class Propose(TensorDictModuleBase):
    """Draw candidate particles from a proposal (or, bootstrap, from the dynamics).

    Writes ``(candidates, x)`` and, for a non-bootstrap proposal, ``log_proposal``.

    Args:
        proposal: a model with ``sample(x_prev, y) -> (x, log_q)``, or ``None``
            for the bootstrap proposal.
        dynamics: the dynamic model (``sample(x_prev)``): the bootstrap proposal
            and the fallback for unobserved rows.

    >>> from tensordict import TensorDict
    >>> from oldpf_td.modules.known import random_walk_dynamics
    >>> td = TensorDict({"particles": TensorDict({"x": torch.zeros(2, 4, 3)}, [2, 4]),
    ...                  "observation": torch.zeros(2, 3)}, [2])
    >>> Propose(None, random_walk_dynamics(3))(td)["candidates", "x"].shape
    torch.Size([2, 4, 3])
    """

    def __init__(
        self,
        proposal: nn.Module | None,
        dynamics: nn.Module,
        particles_key: str = "particles",
        candidates_key: str = "candidates",
        observation_key: str = "observation",
        observed_key: str = "observed",
        log_proposal_key: str = "log_proposal",
        log_transition_key: str = "log_transition",
    ) -> None:
        super().__init__()
        self.proposal, self.dynamics = proposal, dynamics
        self.log_transition_key = log_transition_key
        self.x_prev_key = (particles_key, "x")
        self.candidates_key = candidates_key
        self.observation_key, self.observed_key = observation_key, observed_key
        self.log_proposal_key = log_proposal_key
        self.in_keys = [self.x_prev_key, observation_key]
        self.out_keys = [(candidates_key, "x")] + ([] if proposal is None else [log_proposal_key])

    @property
    def is_bootstrap(self) -> bool:
        return self.proposal is None

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        x_prev = tensordict.get(self.x_prev_key)
        mode = current_mode()
        if self.proposal is None:
            x = self.dynamics.sample(x_prev)
            if mode != "values":
                self._bootstrap_densities(tensordict, x.detach(), mode)
                x = x.detach()
            return self._set_candidates(tensordict, x)
        y = tensordict.get(self.observation_key)
        x, log_q = self.proposal.sample(x_prev, y)
        observed = tensordict.get(self.observed_key, None)
        if observed is not None:
            x = torch.where(observed[:, None, None], x, self.dynamics.sample(x_prev))
        if mode != "values":  # particle values are constants; the proposal density a constant too
            x = x.detach()
            if mode == "marginal":
                particles = tensordict.get(self.x_prev_key[0])
                log_q = marginal_log_density(lambda a, b: self.proposal.log_prob(a, b, y), x, particles)
            log_q = log_q.detach()
        tensordict.set(self.log_proposal_key, log_q)
        return self._set_candidates(tensordict, x)

    def _bootstrap_densities(self, tensordict: TensorDictBase, x: torch.Tensor, mode: str) -> None:
        """Bootstrap proposal, gradient modes: the transition density (with its gradient) and
        the same density as a constant proposal density (see :mod:`~oldpf_td.modules.gradients`)."""
        if mode == "marginal":
            log_p = _marginal_transition(self.dynamics, x, tensordict.get(self.x_prev_key[0]))
        else:
            log_p = self.dynamics.log_prob(x, tensordict.get(self.x_prev_key))
        tensordict.set(self.log_transition_key, log_p)
        tensordict.set(self.log_proposal_key, log_p.detach())

    def _set_candidates(self, tensordict: TensorDictBase, x: torch.Tensor) -> TensorDictBase:
        tensordict.set(self.candidates_key, new_particles({"x": x}, x, tensordict.device))
        return tensordict


def _marginal_transition(dynamics: nn.Module, x: torch.Tensor, particles: TensorDictBase) -> torch.Tensor:
    """The ``marginal`` mode's transition density, all pairs at once where the dynamics can."""
    pairwise = getattr(dynamics, "pairwise_log_prob", None)
    return marginal_log_density(dynamics.log_prob, x, particles, pairwise)


class TransitionDensity(TensorDictModuleBase):
    """Write ``log_transition = log p(x_t | x_{t-1})`` for every candidate."""

    def __init__(
        self,
        dynamics: nn.Module,
        particles_key: str = "particles",
        candidates_key: str = "candidates",
        log_transition_key: str = "log_transition",
    ) -> None:
        super().__init__()
        self.dynamics = dynamics
        self.x_prev_key, self.x_key = (particles_key, "x"), (candidates_key, "x")
        self.log_transition_key = log_transition_key
        self.in_keys = [self.x_prev_key, self.x_key]
        self.out_keys = [log_transition_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        x = tensordict.get(self.x_key)
        if current_mode() == "marginal":
            log_p = _marginal_transition(self.dynamics, x, tensordict.get(self.x_prev_key[0]))
        else:
            log_p = self.dynamics.log_prob(x, tensordict.get(self.x_prev_key))
        tensordict.set(self.log_transition_key, log_p)
        return tensordict


class Likelihood(TensorDictModuleBase):
    """Write ``log_likelihood = log p(y_t | x_t)`` for every candidate."""

    def __init__(
        self,
        measurement: nn.Module,
        candidates_key: str = "candidates",
        observation_key: str = "observation",
        log_likelihood_key: str = "log_likelihood",
    ) -> None:
        super().__init__()
        self.measurement = measurement
        self.x_key = (candidates_key, "x")
        self.observation_key = observation_key
        self.log_likelihood_key = log_likelihood_key
        self.in_keys = [self.x_key, observation_key]
        self.out_keys = [log_likelihood_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        log_l = self.measurement.log_prob(tensordict.get(self.observation_key), tensordict.get(self.x_key))
        tensordict.set(self.log_likelihood_key, log_l)
        return tensordict


class Weigh(TensorDictModuleBase):
    """Update the log-weights and write the log-evidence increment.

    ``log w_t = log w~_{t-1} + log p(y|x) + log p(x|x_prev) - log q(x)`` (the last
    two only for a non-bootstrap proposal), zero increment on unobserved rows.
    Writes the normalised ``(candidates, log_weight)``, ``log_evidence`` ``(B,)``
    ``= log sum_i w_t^i - log sum_j w~_{t-1}^j`` and ``degenerate`` ``(B,)``: rows
    where every log-weight was ``-inf`` (no particle can explain the
    observation). Those rows are reset to uniform weights, their log-evidence
    is ``-inf``, and the flag lets the caller count or stop.

    Args:
        bootstrap: skip the transition and proposal densities (they cancel).
    """

    def __init__(
        self,
        bootstrap: bool,
        particles_key: str = "particles",
        candidates_key: str = "candidates",
        observed_key: str = "observed",
        log_likelihood_key: str = "log_likelihood",
        log_transition_key: str = "log_transition",
        log_proposal_key: str = "log_proposal",
        log_evidence_key: str = "log_evidence",
        degenerate_key: str = "degenerate",
    ) -> None:
        super().__init__()
        self.bootstrap = bootstrap
        self.prev_log_weight_key = (particles_key, "log_weight")
        self.log_weight_key = (candidates_key, "log_weight")
        self.observed_key = observed_key
        self.log_likelihood_key = log_likelihood_key
        self.log_transition_key, self.log_proposal_key = log_transition_key, log_proposal_key
        self.log_evidence_key, self.degenerate_key = log_evidence_key, degenerate_key
        self.in_keys = [self.prev_log_weight_key, log_likelihood_key]
        if not bootstrap:
            self.in_keys += [log_transition_key, log_proposal_key]
        self.out_keys = [self.log_weight_key, log_evidence_key, degenerate_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        prev = tensordict.get(self.prev_log_weight_key)
        increment = tensordict.get(self.log_likelihood_key)
        # Where nothing is observed the increment is zero in value; in the gradient modes it
        # keeps the transition density's gradient (log p - stop_grad(log p)).
        unobserved = None
        if current_mode() != "values":
            log_p = tensordict.get(self.log_transition_key)
            increment = increment + log_p - tensordict.get(self.log_proposal_key).detach()
            unobserved = log_p - log_p.detach()
        elif not self.bootstrap:
            increment = (
                increment + tensordict.get(self.log_transition_key) - tensordict.get(self.log_proposal_key)
            )
        observed = tensordict.get(self.observed_key, None)
        if observed is not None:
            fallback = torch.zeros_like(increment) if unobserved is None else unobserved
            increment = torch.where(observed.unsqueeze(-1), increment, fallback)
        unnormalised = prev + increment
        # Both normalisers in one call: at a few hundred particles logsumexp's fixed
        # cost is several times its arithmetic (the rows are reduced independently,
        # so the values are those of two separate calls).
        total, prev_total = torch.logsumexp(torch.stack((unnormalised, prev)), -1, keepdim=True).unbind(0)
        degenerate = torch.isneginf(total)
        log_weight = torch.where(
            degenerate, -math.log(prev.shape[-1]), unnormalised - total.masked_fill(degenerate, 0.0)
        )
        if unobserved is not None:
            # Gradient modes: the previous weights' normaliser is a constant, so the summed
            # increments' gradient is exactly the weighted sum over the ancestral paths.
            prev_total = prev_total.detach()
        set_computed(tensordict, self.log_weight_key, log_weight)
        set_computed(tensordict, self.log_evidence_key, (total - prev_total).squeeze(-1))
        set_computed(tensordict, self.degenerate_key, degenerate.squeeze(-1))
        return tensordict


class Estimate(TensorDictModuleBase):
    """Write the weighted-mean state estimate ``sum_i w_t^i x_t^i`` ``(B, d_x)``."""

    def __init__(self, candidates_key: str = "candidates", estimate_key: str = "estimate") -> None:
        super().__init__()
        self.x_key, self.log_weight_key = (candidates_key, "x"), (candidates_key, "log_weight")
        self.estimate_key = estimate_key
        self.in_keys = [self.x_key, self.log_weight_key]
        self.out_keys = [estimate_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        weight = tensordict.get(self.log_weight_key).exp().unsqueeze(-2)
        estimate = (weight @ tensordict.get(self.x_key)).squeeze(-2)
        set_computed(tensordict, self.estimate_key, estimate)
        return tensordict
