"""The ``paris`` resampling gradient: the score by online smoothing (PaRIS), carried across windows.

By the Fisher identity the score of the history is the smoothed expectation
``grad log p(y_{1:t}) = E[sum_s grad log f(x_s | x_{s-1}) g(y_s | x_s) | y_{1:t}]``, an additive
functional of the path. PaRIS (Olsson and Westerborn, 2017) carries, per particle ``i``, an
estimate ``tau_t^i`` of its expectation given ``x_t = x_t^i``:

    tau_t^i = (1/K) sum_k [tau_{t-1}^{J_k} + grad log f(x_t^i | x_{t-1}^{J_k})] + grad log g(y_t | x_t^i),

with ``J_1..J_K`` drawn from the backward kernel ``P(J = j) ∝ W_{t-1}^j f(x_t^i | x_{t-1}^j)``
over the weighted cloud at ``t - 1`` (before its resampling), and estimates the score by
``sum_i W_t^i tau_t^i``. Here ``tau`` is never formed as a vector inside a window: the step
module :class:`BackwardSmoothing` carries the scalar statistic ``T_t^i`` of the same recursion
with log-densities in place of their gradients (particle values constants, the draws constants),
so ``tau_t^i = d T_t^i / d theta`` by autograd. At the end of a window the ``(B, N, P)``
Jacobian of the carried statistics is taken (as :mod:`oldpf_td.modules.recursive_score` does for
the log-weights) and stored in the particle state, under :data:`SCORE_PARIS_STATISTIC` and
:data:`SCORE_CLOUD_PARIS_STATISTIC`; the next window gives it back as the gradient of a
statistic of value zero. The window's objective adds
``S_end - S_start`` (value zero), ``S = sum_j stop_grad(W^j) T^j`` over the cloud, so the
windows' gradients add up to the PaRIS estimate of the whole history's score. The statistic's
value is never read (only its gradient): the carried value is zero.

The backward draws are exact draws from the backward kernel, by one of two samplers
(``sampler``, see :data:`BACKWARD_SAMPLERS`):

- ``rejection`` (Olsson and Westerborn's accept-reject, O(N K) expected a step): propose
  ``j ~ W_{t-1}`` and accept with probability ``f(x_t^i | x_{t-1}^j) / max_j' f(x_t^i | .)``, the
  bound from the dynamics' ``max_log_prob(x)`` (:meth:`~oldpf_td.modules.dynamics.FlowDynamics.
  max_log_prob`); after :data:`REJECTION_ROUNDS` rounds the draws still pending are drawn exactly
  (below), for their particles only. Each accepted draw follows the kernel whatever its round,
  so the hybrid is exact.
- ``exact``: the ``N x M`` backward kernel is formed (the dynamics' ``pairwise_log_prob``,
  without a graph) and ``K`` indices per particle are drawn from it by inverse CDF: O(N^2 d) a
  step, like ``marginal``.

``auto`` (the default) takes ``rejection`` where the dynamics have ``max_log_prob``, else
``exact``. Either way the graph kept for the backward pass is O(N K) a step (the ``K`` drawn
transition densities per particle), not the mixture's.

Cost and memory of the carried state: ``2 B N P`` floats (the scores of the statistic of the
particles and of the cloud before the last resampling), as ``recursive``; see
``docs/speed.md``.

>>> import torch
>>> from tensordict import TensorDict
>>> from oldpf_td.modules.linear_gaussian import linear_gaussian_dynamics
>>> from oldpf_td.modules.gradients import resampling_gradient_mode
>>> step = BackwardSmoothing(linear_gaussian_dynamics(torch.eye(1), torch.eye(1)), draws=2)
>>> root = TensorDict({"particles": TensorDict({"x": torch.zeros(1, 3, 1),
...     "log_weight": torch.full((1, 3), -1.0986)}, [1, 3]),
...     "candidates": TensorDict({"x": torch.ones(1, 3, 1)}, [1, 3]),
...     "log_likelihood": torch.zeros(1, 3)}, [1])
>>> with resampling_gradient_mode("paris"):
...     step(root)["candidates", PARIS_STATISTIC].shape
torch.Size([1, 3])
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from oldpf_td.checks import check_integer, check_output, require_method
from oldpf_td.modules.components import Propose, pairwise_transition_log_prob, transition_log_prob
from oldpf_td.modules.filter import FilterStep, ParticleFilter
from oldpf_td.modules.gradients import (
    CLOUD_LOG_WEIGHT,
    CLOUD_PARIS_STATISTIC,
    CLOUD_X,
    PARIS_STATISTIC,
    current_mode,
)
from oldpf_td.modules.resampling import Resampler, gather_leaf

__all__ = [
    "BACKWARD_SAMPLERS",
    "DEFAULT_BACKWARD_DRAWS",
    "PARIS_SCORED_LEAVES",
    "SCORE_CLOUD_PARIS_STATISTIC",
    "SCORE_PARIS_STATISTIC",
    "BackwardSmoothing",
    "cloud_of",
    "smoothed_score_surrogate",
    "with_backward_smoothing",
]

#: ``K``: Olsson and Westerborn show the PaRIS estimator stable in time for any fixed ``K >= 2``.
DEFAULT_BACKWARD_DRAWS = 2
#: How the backward indices are drawn (see the module docstring).
BACKWARD_SAMPLERS = ("auto", "rejection", "exact")
#: Accept-reject rounds before the pending draws are drawn exactly.
REJECTION_ROUNDS = 10
#: How far (in log-density) a transition density may exceed the dynamics' ``max_log_prob`` by
#: rounding before the bound is refused as wrong.
BOUND_ROUNDING = 1e-4
#: The carried ``d T / d theta`` ``(B, N, P)`` of the particles' statistic.
SCORE_PARIS_STATISTIC = "score_paris_statistic"
#: The same of the cloud before the last resampling.
SCORE_CLOUD_PARIS_STATISTIC = "score_cloud_paris_statistic"
#: Each statistic leaf and the leaf of its score (for :func:`~oldpf_td.modules.recursive_score.
#: attach_score` and :func:`~oldpf_td.modules.recursive_score.inject_score`).
PARIS_SCORED_LEAVES = {
    PARIS_STATISTIC: SCORE_PARIS_STATISTIC,
    CLOUD_PARIS_STATISTIC: SCORE_CLOUD_PARIS_STATISTIC,
}


class BackwardSmoothing(TensorDictModuleBase):
    """The PaRIS update of the candidates' statistic ``T`` (a no-op outside the ``paris`` mode).

    Reads the previous particle state (its cloud before resampling where it kept one: ``x``,
    normalised log-weights and statistic; a state without a statistic has ``T = 0``), the
    candidates' ``x``, ``log_likelihood`` and the optional ``observed`` mask; writes the
    candidates' :data:`~oldpf_td.modules.gradients.PARIS_STATISTIC` ``(B, N)``, with the graph
    of its log-densities in the parameters (``log_likelihood`` counts on observed rows only).
    The ``K`` backward indices are drawn with torch's default generator (the filter's
    ``generator`` inside a filter call).

    Args:
        dynamics: the dynamic model (``log_prob(x, x_prev)``; ``pairwise_log_prob`` where it
            has one, for the exact backward kernel; ``max_log_prob(x)`` for the accept-reject
            sampler).
        draws: ``K >= 1`` backward draws per particle.
        sampler: one of :data:`BACKWARD_SAMPLERS` (see the module docstring).

    Raises:
        ValueError: an unknown ``sampler``; a particle whose backward kernel has no mass (every
            transition density to the previous cloud is zero), naming the row; a transition
            density above the dynamics' ``max_log_prob`` (a wrong bound), naming the dynamics.
        TypeError: ``sampler="rejection"`` with dynamics without ``max_log_prob``.
    """

    def __init__(
        self, dynamics: nn.Module, draws: int = DEFAULT_BACKWARD_DRAWS, sampler: str = "auto"
    ) -> None:
        super().__init__()
        check_integer("backward_draws", draws, 1)
        if sampler not in BACKWARD_SAMPLERS:
            raise ValueError(f"backward_sampler: expected one of {list(BACKWARD_SAMPLERS)}, got {sampler!r}")
        bounded = callable(getattr(dynamics, "max_log_prob", None))
        if sampler == "rejection":
            require_method(dynamics, "max_log_prob", "dynamics", "backward_sampler='rejection' (its bound)")
        self.dynamics, self.draws = dynamics, draws
        self.sampler = sampler if sampler != "auto" else "rejection" if bounded else "exact"
        self.in_keys = [("particles", "x"), ("candidates", "x"), "log_likelihood"]
        self.out_keys = [("candidates", PARIS_STATISTIC)]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if current_mode() != "paris":
            return tensordict
        prev_x, prev_log_weight, prev_statistic = cloud_of(tensordict.get("particles"))
        candidates = tensordict.get("candidates")
        x = candidates.get("x").detach()
        index = self.backward_indices(x, prev_x.detach(), prev_log_weight.detach())
        batch, n, k = index.shape
        flat_index = index.reshape(batch, n * k)
        drawn_prev = gather_leaf(prev_x.detach(), flat_index)
        repeated = x.repeat_interleave(k, 1)
        log_f = transition_log_prob(self.dynamics, repeated, drawn_prev).reshape(batch, n, k)
        statistic = log_f.mean(-1)
        if prev_statistic is not None:
            statistic = statistic + gather_leaf(prev_statistic, flat_index).reshape(batch, n, k).mean(-1)
        log_g = tensordict.get("log_likelihood")
        observed = tensordict.get("observed", None)
        if observed is not None:
            log_g = torch.where(observed.unsqueeze(-1), log_g, torch.zeros_like(log_g))
        candidates.set(PARIS_STATISTIC, statistic + log_g)
        return tensordict

    def backward_indices(
        self, x: torch.Tensor, prev_x: torch.Tensor, prev_log_weight: torch.Tensor
    ) -> torch.Tensor:
        """``K`` draws ``(B, N, K)`` from ``P(J = j | i) ∝ W^j f(x^i | x_prev^j)`` (no graph).

        Args:
            x: the new particles ``(B, N, d)``.
            prev_x: the previous cloud ``(B, M, d)``.
            prev_log_weight: its normalised log-weights ``(B, M)``.
        """
        with torch.no_grad():
            if self.sampler == "exact":
                return self._exact(x, prev_x, prev_log_weight)
            return self._rejection(x, prev_x, prev_log_weight)

    def _exact(
        self,
        x: torch.Tensor,
        prev_x: torch.Tensor,
        prev_log_weight: torch.Tensor,
        uniforms: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Inverse-CDF draws from the formed ``(B, N, M)`` kernel (``uniforms``: ``(B, N, K)``;
        ``None``: drawn here)."""
        logits = pairwise_transition_log_prob(self.dynamics, x, prev_x) + prev_log_weight.unsqueeze(1)
        normaliser = torch.logsumexp(logits, -1, keepdim=True)
        empty = torch.isneginf(normaliser) | torch.isnan(normaliser)
        if bool(empty.any()):
            b, i, _ = empty.nonzero()[0].tolist()
            raise ValueError(
                f"resampling_gradient='paris': particle {i} of row {b} has a backward kernel without "
                "mass (its transition density from every particle of the previous cloud is zero)"
            )
        cdf = (logits - normaliser).exp().cumsum(-1)
        return _inverse_cdf(cdf, (*x.shape[:2], self.draws), uniforms)

    def _rejection(
        self, x: torch.Tensor, prev_x: torch.Tensor, prev_log_weight: torch.Tensor
    ) -> torch.Tensor:
        """Accept-reject rounds (proposals from the weights), then exact draws for what is pending.

        Every round runs, and the fallback's uniforms are drawn whether or not a draw is pending:
        how many numbers the generator gives does not depend on the values, so a row's draws do
        not depend on the other rows (an ensemble's members are their single runs)."""
        batch, n, _ = x.shape
        k = self.draws
        bound = check_output(self.dynamics.max_log_prob(x), (batch, n), self.dynamics, "max_log_prob(x)")
        bound = bound.repeat_interleave(k, 1)
        repeated = x.repeat_interleave(k, 1)
        weight_cdf = prev_log_weight.exp().cumsum(-1)
        index = torch.zeros(batch, n * k, dtype=torch.long, device=x.device)
        pending = torch.ones(batch, n * k, dtype=torch.bool, device=x.device)
        fallback = torch.rand(batch, n, k, dtype=x.dtype, device=x.device)
        for _ in range(REJECTION_ROUNDS):
            proposal = _inverse_cdf(weight_cdf, (batch, n * k))
            log_f = transition_log_prob(self.dynamics, repeated, gather_leaf(prev_x, proposal))
            excess = (log_f - bound).max()
            if excess > BOUND_ROUNDING:
                raise ValueError(
                    f"dynamics {type(self.dynamics).__name__}: log_prob(x, x_prev) exceeds "
                    f"max_log_prob(x) by {excess.item():.3g}; the accept-reject backward draws need a bound"
                )
            accepted = pending & (torch.rand_like(log_f).log() < log_f - bound)
            index = torch.where(accepted, proposal, index)
            pending = pending & ~accepted
        index, pending = index.reshape(batch, n, k), pending.reshape(batch, n, k)
        if not bool(pending.any()):
            return index
        return self._exact_for_pending(x, prev_x, prev_log_weight, index, pending, fallback)

    def _exact_for_pending(
        self,
        x: torch.Tensor,
        prev_x: torch.Tensor,
        prev_log_weight: torch.Tensor,
        index: torch.Tensor,
        pending: torch.Tensor,
        uniforms: torch.Tensor,
    ) -> torch.Tensor:
        """``index`` with its pending draws drawn exactly (by ``uniforms`` ``(B, N, K)``), the
        kernel formed for their particles only (the rows padded to the row with the most)."""
        particle_pending = pending.any(-1)  # (B, N)
        most = int(particle_pending.sum(-1).max())
        pending_first = torch.argsort((~particle_pending).to(torch.int8), dim=1, stable=True)
        order = pending_first[:, :most]
        rows = order.unsqueeze(-1).expand(-1, -1, self.draws)
        exact = self._exact(gather_leaf(x, order), prev_x, prev_log_weight, uniforms.gather(1, rows))
        chosen = torch.where(pending.gather(1, rows), exact, index.gather(1, rows))
        return index.scatter(1, rows, chosen)


def _inverse_cdf(
    cdf: torch.Tensor, shape: tuple[int, ...], uniforms: torch.Tensor | None = None
) -> torch.Tensor:
    """Indices ``shape`` (``(B, ...)``) drawn from the unnormalised CDF ``cdf`` ``(B, M)`` or
    ``(B, N, M)`` (one per leading row of ``shape``'s first ``cdf.dim() - 1`` dimensions), by
    ``uniforms`` of that shape (``None``: drawn here)."""
    if uniforms is None:
        uniforms = torch.rand(*shape, dtype=cdf.dtype, device=cdf.device)
    index = torch.searchsorted(cdf.contiguous(), (uniforms * cdf[..., -1:]).contiguous(), right=True)
    return index.clamp_(max=cdf.shape[-1] - 1)  # u below the total: the clamp catches rounding only


def cloud_of(particles: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """The weighted cloud of a particle state: ``(x, log_weight, statistic)``, the cloud before the
    last resampling where the state kept one, else the state itself (``statistic`` ``None``
    where it has none).

    >>> from tensordict import TensorDict
    >>> state = TensorDict({"x": torch.zeros(1, 2, 1), "log_weight": torch.zeros(1, 2)}, [1, 2])
    >>> cloud_of(state)[2] is None
    True
    """
    if CLOUD_X in particles.keys():
        return (
            particles.get(CLOUD_X),
            particles.get(CLOUD_LOG_WEIGHT),
            particles.get(CLOUD_PARIS_STATISTIC, None),
        )
    return particles.get("x"), particles.get("log_weight"), particles.get(PARIS_STATISTIC, None)


def smoothed_score_surrogate(particles: TensorDictBase) -> torch.Tensor:
    """``S = sum_j stop_grad(W^j) T^j`` over the state's weighted cloud, per row ``(B,)``: its
    gradient is the PaRIS estimate of the score (zero where the state has no statistic).

    >>> from tensordict import TensorDict
    >>> theta = torch.tensor(2.0, requires_grad=True)
    >>> state = TensorDict({"x": torch.zeros(1, 2, 1), "log_weight": torch.log(torch.tensor([[0.25, 0.75]])),
    ...     PARIS_STATISTIC: torch.stack([theta, 3 * theta]).reshape(1, 2)}, [1, 2])
    >>> torch.autograd.grad(smoothed_score_surrogate(state).sum(), theta)[0].item()
    2.5
    """
    _, log_weight, statistic = cloud_of(particles)
    if statistic is None:
        return log_weight.new_zeros(log_weight.shape[0])
    return (log_weight.detach().exp() * statistic).sum(-1)


def with_backward_smoothing(
    particle_filter: ParticleFilter, draws: int = DEFAULT_BACKWARD_DRAWS, sampler: str = "auto"
) -> ParticleFilter:
    """A filter that runs ``particle_filter``'s step with a :class:`BackwardSmoothing` module before
    its resampler, sharing its models (and parameters), unfused.

    Raises:
        TypeError: a step without a :class:`~oldpf_td.modules.components.Propose` module (the
            dynamics) or a :class:`~oldpf_td.modules.resampling.Resampler`.

    >>> from oldpf_td.modules.linear_gaussian import random_walk_dynamics, identity_measurement
    >>> from oldpf_td.modules.priors import GaussianPrior
    >>> from oldpf_td.modules.filter import build_filter
    >>> pf = build_filter(dynamics=random_walk_dynamics(1), measurement=identity_measurement(1),
    ...                   prior=GaussianPrior(torch.zeros(1), torch.eye(1)), num_particles=4)
    >>> list(with_backward_smoothing(pf, 2).step.module)
    ['propose', 'likelihood', 'weigh', 'estimate', 'backward_smoothing', 'resample']
    """
    container = particle_filter.step.module
    named = list(container.items() if isinstance(container, nn.ModuleDict) else enumerate(container))
    propose = next((m for _, m in named if isinstance(m, Propose)), None)
    position = next((i for i, (_, m) in enumerate(named) if isinstance(m, Resampler)), None)
    if propose is None or position is None:
        raise TypeError(
            "resampling_gradient='paris' needs a filter step with a Propose module (the dynamics) "
            "and a Resampler, as build_filter composes it"
        )
    items = [(str(name), module) for name, module in named]
    items.insert(position, ("backward_smoothing", BackwardSmoothing(propose.dynamics, draws, sampler)))
    return ParticleFilter(
        FilterStep(dict(items)),
        particle_filter.prior,
        particle_filter.num_particles,
        particle_filter.state_dim,
        particle_filter.obs_dim,
        particle_filter.observation_key,
        particle_filter.outputs,
        fused=False,
    )
