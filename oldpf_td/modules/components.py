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
import warnings
import weakref

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from oldpf_td.checks import check_output, require_method
from oldpf_td.modules.gradients import current_mode, marginal_log_density, pairwise_log_density
from oldpf_td.modules.tensordict_shortcuts import (
    any_on_host,
    host_reads_are_cheap,
    new_particles,
    set_computed,
)

__all__ = [
    "Estimate",
    "Likelihood",
    "Propose",
    "TransitionDensity",
    "Weigh",
    "check_pairwise_orientation",
    "condition_on_label",
    "pairwise_transition_log_prob",
    "transition_log_prob",
    "weigh",
    "weighted_mean",
]


class Propose(TensorDictModuleBase):
    """Draw candidate particles from a proposal (or, bootstrap, from the dynamics).

    Writes ``(candidates, x)`` and, for a non-bootstrap proposal, ``log_proposal``.

    Args:
        proposal: a model with ``sample(x_prev, y) -> (x, log_q)``, or ``None``
            for the bootstrap proposal.
        dynamics: the dynamic model (``sample(x_prev)``): the bootstrap proposal
            and the fallback for unobserved rows.
        particles_key: the previous particles' key.
        candidates_key: where the candidate particles are written.
        observation_key: the observation's key.
        observed_key: the optional ``(B,)`` mask of observed rows.
        log_proposal_key: where ``log q`` ``(B, N)`` is written (not for the bootstrap proposal).
        log_transition_key: where a bootstrap proposal writes ``log p(x_t | x_{t-1})`` in the
            gradient modes that need it (:mod:`~oldpf_td.modules.gradients`).

    The models' outputs are checked against the protocol's shapes (``docs/model-protocol.md``):
    another shape raises a ``ValueError`` naming the model and the shape expected.

    >>> from tensordict import TensorDict
    >>> from oldpf_td.modules.linear_gaussian import random_walk_dynamics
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
        mode = current_mode()
        bootstrap = self.proposal is None
        x, log_q, log_p = self.draw(
            tensordict.get(self.x_prev_key),
            None if bootstrap else tensordict.get(self.observation_key),
            None if bootstrap else tensordict.get(self.observed_key, None),
            mode,
            tensordict.get(self.x_prev_key[0]) if mode == "marginal" else None,
        )
        if log_p is not None:
            tensordict.set(self.log_transition_key, log_p)
        if log_q is not None:
            tensordict.set(self.log_proposal_key, log_q)
        tensordict.set(self.candidates_key, new_particles({"x": x}, x, tensordict.device))
        return tensordict

    def draw(
        self,
        x_prev: torch.Tensor,
        y: torch.Tensor | None,
        observed: torch.Tensor | None,
        mode: str,
        particles: TensorDictBase | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
        """The step's draw on plain tensors: ``(x, log_proposal, log_transition)``.

        Args:
            x_prev: the previous particles ``(B, N, d_x)``.
            y: the observation ``(B, d_y)`` (read by a non-bootstrap proposal only).
            observed: the ``(B,)`` mask of observed rows, or ``None`` (all observed).
            mode: the resampling gradient mode (:func:`~oldpf_td.modules.gradients.current_mode`).
            particles: the previous particle state, read in the ``marginal`` mode only.

        Returns:
            The candidates ``x``; ``log_proposal`` (``None`` for the bootstrap proposal in the
            ``values`` mode); ``log_transition`` where the draw computes it (the bootstrap
            proposal in a gradient mode: see :mod:`~oldpf_td.modules.gradients`), else ``None``.
        """
        if self.proposal is None:
            dynamics = self.dynamics  # a submodule: one lookup through nn.Module's __getattr__
            x = check_output(dynamics.sample(x_prev), x_prev.shape, dynamics, "sample(x_prev)")
            if mode == "values":
                return x, None, None
            # The transition density (with its gradient) and the same density as a constant
            # proposal density; the candidates are constants.
            require_method(dynamics, "log_prob", "dynamics", f"a bootstrap filter's {mode} gradient")
            drawn = x.detach()
            if mode == "marginal":
                log_p = _marginal_transition(dynamics, drawn, particles)
            else:
                log_p = transition_log_prob(dynamics, drawn, x_prev)
            return x.detach(), log_p.detach(), log_p
        x, log_q = self.proposal.sample(x_prev, y)
        check_output(x, x_prev.shape, self.proposal, "sample(x_prev, y)[0]")
        check_output(log_q, x_prev.shape[:2], self.proposal, "sample(x_prev, y)[1]")
        if observed is not None:
            x = torch.where(observed[:, None, None], x, self.dynamics.sample(x_prev))
        if mode != "values":  # particle values are constants; the proposal density a constant too
            x = x.detach()
            if mode == "marginal":
                log_q = marginal_log_density(lambda a, b: self._proposal_log_prob(a, b, y), x, particles)
            log_q = log_q.detach()
        return x, log_q, None

    def _proposal_log_prob(self, x: torch.Tensor, x_prev: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """The proposal's ``log_prob(x, x_prev, y)``, its shape checked."""
        log_q = self.proposal.log_prob(x, x_prev, y)
        return check_output(log_q, x.shape[:2], self.proposal, "log_prob(x, x_prev, y)")


def transition_log_prob(dynamics: nn.Module, x: torch.Tensor, x_prev: torch.Tensor) -> torch.Tensor:
    """``dynamics.log_prob(x, x_prev)`` ``(B, N)``, its shape checked (:func:`~oldpf_td.checks.check_output`).

    >>> from oldpf_td.modules.linear_gaussian import random_walk_dynamics
    >>> transition_log_prob(random_walk_dynamics(2), torch.zeros(3, 4, 2), torch.zeros(3, 4, 2)).shape
    torch.Size([3, 4])
    """
    return check_output(dynamics.log_prob(x, x_prev), x.shape[:2], dynamics, "log_prob(x, x_prev)")


#: Dynamics whose ``pairwise_log_prob`` was compared with ``log_prob`` (once each), and
#: dynamics classes warned about the broadcast fallback (once each).
_PAIRWISE_CHECKED: weakref.WeakSet = weakref.WeakSet()
_FALLBACK_WARNED: set[type] = set()


def _marginal_transition(dynamics: nn.Module, x: torch.Tensor, particles: TensorDictBase) -> torch.Tensor:
    """The ``marginal`` mode's transition density, all pairs at once where the dynamics can."""
    log_prob, pairs = _transition_kernels(dynamics, x, particles.get("x"))
    return marginal_log_density(log_prob, x, particles, pairs)


def pairwise_transition_log_prob(dynamics: nn.Module, x: torch.Tensor, x_prev: torch.Tensor) -> torch.Tensor:
    """``out[b, i, j] = log p(x[b, i] | x_prev[b, j])`` ``(B, N, M)``: the dynamics'
    ``pairwise_log_prob`` where it has one (its orientation checked once per model), else
    ``log_prob`` on the expanded pairs (with a warning, once per class).

    >>> from oldpf_td.modules.linear_gaussian import linear_gaussian_dynamics
    >>> dynamics = linear_gaussian_dynamics(torch.eye(1), torch.eye(1))
    >>> pairwise_transition_log_prob(dynamics, torch.zeros(2, 3, 1), torch.zeros(2, 4, 1)).shape
    torch.Size([2, 3, 4])
    """
    log_prob, pairs = _transition_kernels(dynamics, x, x_prev)
    return pairwise_log_density(log_prob, pairs, x, x_prev)


def _transition_kernels(dynamics: nn.Module, x: torch.Tensor, x_prev: torch.Tensor):
    """The dynamics' checked ``log_prob`` and (``None`` where it has none) ``pairwise_log_prob``."""
    pairwise = getattr(dynamics, "pairwise_log_prob", None)
    if pairwise is None:
        _warn_broadcast_fallback(dynamics)
    elif dynamics not in _PAIRWISE_CHECKED:
        check_pairwise_orientation(dynamics, x, x_prev)
        _PAIRWISE_CHECKED.add(dynamics)

    def log_prob(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        return transition_log_prob(dynamics, a, b)

    def pairs(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        out = pairwise(a, b)
        expected = (*a.shape[:2], b.shape[1])
        return check_output(out, expected, dynamics, "pairwise_log_prob(x, x_prev)")

    return log_prob, None if pairwise is None else pairs


def _warn_broadcast_fallback(dynamics: nn.Module) -> None:
    """Warn once per dynamics class that the ``marginal`` mode broadcasts ``log_prob``."""
    kind = type(dynamics)
    if kind in _FALLBACK_WARNED:
        return
    _FALLBACK_WARNED.add(kind)
    warnings.warn(
        f"dynamics {kind.__name__} has no pairwise_log_prob(x, x_prev): the marginal (and paris) "
        "resampling gradient evaluates log_prob on all N x M expanded pairs instead, several times slower; "
        "see docs/model-protocol.md",
        stacklevel=4,
    )


def check_pairwise_orientation(dynamics: nn.Module, x: torch.Tensor, x_prev: torch.Tensor) -> None:
    """A ``ValueError`` unless ``dynamics.pairwise_log_prob(x, x_prev)[b, i, j]`` is
    ``log_prob(x[b, i], x_prev[b, j])``, checked on the first (up to) three of each.

    A transposed matrix (``[b, j, i]``) is named as such; a kernel symmetric in its two
    arguments cannot be told from its transpose, and passes.

    Args:
        dynamics: a model with ``log_prob(x, x_prev)`` and ``pairwise_log_prob(x, x_prev)``.
        x: new particles ``(B, N, d_x)``.
        x_prev: previous particles ``(B, M, d_x)``.

    >>> from oldpf_td.modules.linear_gaussian import linear_gaussian_dynamics
    >>> dynamics = linear_gaussian_dynamics(2.0 * torch.eye(1), torch.eye(1))
    >>> check_pairwise_orientation(dynamics, torch.randn(1, 3, 1), torch.randn(1, 3, 1))
    """
    k = min(x.shape[1], x_prev.shape[1], 3)
    a, b = x[:, :k].detach(), x_prev[:, :k].detach()
    batch, d = a.shape[0], a.shape[-1]
    with torch.no_grad():
        pairs = dynamics.pairwise_log_prob(a, b)
        check_output(pairs, (batch, k, k), dynamics, "pairwise_log_prob(x, x_prev)")
        reference = dynamics.log_prob(
            a.unsqueeze(2).expand(batch, k, k, d).reshape(batch, k * k, d),
            b.unsqueeze(1).expand(batch, k, k, d).reshape(batch, k * k, d),
        ).reshape(batch, k, k)
    if _close(pairs, reference):
        return
    name = f"{type(dynamics).__name__}.pairwise_log_prob(x, x_prev)"
    if _close(pairs, reference.transpose(1, 2)):
        raise ValueError(
            f"{name} looks transposed: expected out[b, i, j] = log p(x[b, i] | x_prev[b, j]) "
            "(new particles on the middle axis, previous ones on the last), got out[b, j, i]"
        )
    raise ValueError(f"{name} disagrees with log_prob(x, x_prev) on the pairs it was checked on")


def _close(a: torch.Tensor, b: torch.Tensor) -> bool:
    tolerance = 1e-3 if a.dtype in (torch.float16, torch.bfloat16, torch.float32) else 1e-8
    return bool(torch.allclose(a, b, rtol=tolerance, atol=tolerance * (1.0 + b.abs().max().item())))


class TransitionDensity(TensorDictModuleBase):
    """Write ``log_transition = log p(x_t | x_{t-1})`` for every candidate.

    Args:
        dynamics: the dynamic model, ``log_prob(x, x_prev)`` to ``(B, N)`` (checked).
        particles_key: the previous particles' key.
        candidates_key: the candidate particles' key.
        log_transition_key: where ``log p(x_t | x_{t-1})`` ``(B, N)`` is written.
    """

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
        mode = current_mode()
        particles = tensordict.get(self.x_prev_key[0]) if mode == "marginal" else None
        log_p = self.density(tensordict.get(self.x_key), tensordict.get(self.x_prev_key), mode, particles)
        tensordict.set(self.log_transition_key, log_p)
        return tensordict

    def density(
        self, x: torch.Tensor, x_prev: torch.Tensor, mode: str, particles: TensorDictBase | None = None
    ) -> torch.Tensor:
        """``log p(x | x_prev)`` ``(B, N)`` on plain tensors (``particles``: the previous particle
        state, read in the ``marginal`` mode only, where the density is the mixture over it)."""
        if mode == "marginal":
            return _marginal_transition(self.dynamics, x, particles)
        return transition_log_prob(self.dynamics, x, x_prev)


class Likelihood(TensorDictModuleBase):
    """Write ``log_likelihood = log p(y_t | x_t)`` for every candidate.

    Args:
        measurement: the measurement model, ``log_prob(y, x)`` ``(B, d_y)``, ``(B, N, d_x)`` to
            ``(B, N)`` (checked: another shape raises naming the model).
        candidates_key: the candidate particles' key.
        observation_key: the observation's key.
        log_likelihood_key: where ``log p(y_t | x_t)`` ``(B, N)`` is written.
    """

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
        log_l = self.density(tensordict.get(self.observation_key), tensordict.get(self.x_key))
        tensordict.set(self.log_likelihood_key, log_l)
        return tensordict

    def density(self, y: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """``log p(y | x)`` ``(B, N)`` on plain tensors, its shape checked."""
        measurement = self.measurement  # a submodule: one lookup through nn.Module's __getattr__
        return check_output(measurement.log_prob(y, x), x.shape[:2], measurement, "log_prob(y, x)")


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
        particles_key: the previous particles' key (their normalised ``log_weight``).
        candidates_key: where the candidates' normalised ``log_weight`` is written.
        observed_key: the optional ``(B,)`` mask of observed rows.
        log_likelihood_key: the ``log p(y_t | x_t)`` key.
        log_transition_key: the ``log p(x_t | x_{t-1})`` key.
        log_proposal_key: the ``log q`` key.
        log_evidence_key: where the ``(B,)`` log-evidence increment is written.
        degenerate_key: where the ``(B,)`` degenerate flag is written.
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
        mode = current_mode()
        densities = mode != "values" or not self.bootstrap
        log_weight, log_evidence, degenerate = weigh(
            tensordict.get(self.prev_log_weight_key),
            tensordict.get(self.log_likelihood_key),
            tensordict.get(self.log_transition_key) if densities else None,
            tensordict.get(self.log_proposal_key) if densities else None,
            tensordict.get(self.observed_key, None),
            mode,
        )
        set_computed(tensordict, self.log_weight_key, log_weight)
        set_computed(tensordict, self.log_evidence_key, log_evidence)
        set_computed(tensordict, self.degenerate_key, degenerate)
        return tensordict


def weigh(
    prev: torch.Tensor,
    log_likelihood: torch.Tensor,
    log_transition: torch.Tensor | None,
    log_proposal: torch.Tensor | None,
    observed: torch.Tensor | None,
    mode: str,
    prev_total: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:class:`Weigh` on plain tensors: ``(log_weight, log_evidence, degenerate)``.

    Args:
        prev: the previous normalised log-weights ``(B, N)``.
        log_likelihood: ``log p(y | x)`` ``(B, N)``.
        log_transition: ``log p(x | x_prev)`` ``(B, N)``, or ``None`` (a bootstrap filter in
            the ``values`` mode, where it cancels with the proposal density).
        log_proposal: ``log q(x)`` ``(B, N)``, given with ``log_transition``.
        observed: the ``(B,)`` mask of observed rows, or ``None`` (all observed).
        mode: the resampling gradient mode.
        prev_total: ``logsumexp(prev, -1, keepdim=True)`` ``(B, 1)`` where the caller knows it
            (the fused step, for the uniform weights it carries after resampling every row),
            or ``None``: computed here, beside the new weights' normaliser.

    >>> lw, ev, degenerate = weigh(torch.zeros(1, 2), torch.tensor([[0.0, -math.inf]]),
    ...                            None, None, None, "values")
    >>> lw.exp().tolist(), ev.tolist(), degenerate.tolist()
    ([[1.0, 0.0]], [-0.6931471824645996], [False])
    """
    increment = log_likelihood
    # Where nothing is observed the increment is zero in value; in the gradient modes it
    # keeps the transition density's gradient (log p - stop_grad(log p)).
    unobserved = None
    if mode != "values":
        increment = increment + log_transition - log_proposal.detach()
        unobserved = log_transition - log_transition.detach()
    elif log_transition is not None:
        increment = increment + log_transition - log_proposal
    if observed is not None:
        fallback = torch.zeros_like(increment) if unobserved is None else unobserved
        increment = torch.where(observed.unsqueeze(-1), increment, fallback)
    unnormalised = prev + increment
    # Both normalisers in one call: at a few hundred particles logsumexp's fixed
    # cost is several times its arithmetic (the rows are reduced independently,
    # so the values are those of two separate calls).
    if prev_total is None:
        total, prev_total = torch.logsumexp(torch.stack((unnormalised, prev)), -1, keepdim=True).unbind(0)
    else:
        total = torch.logsumexp(unnormalised, -1, keepdim=True)
    degenerate = torch.isneginf(total)
    if host_reads_are_cheap(total) and not any_on_host(degenerate):
        log_weight = unnormalised - total  # the guarded expression's value where no row is degenerate
    else:
        log_weight = torch.where(
            degenerate, -math.log(prev.shape[-1]), unnormalised - total.masked_fill(degenerate, 0.0)
        )
    if unobserved is not None:
        # Gradient modes: the previous weights' normaliser is a constant, so the summed
        # increments' gradient is exactly the weighted sum over the ancestral paths.
        prev_total = prev_total.detach()
    return log_weight, (total - prev_total).squeeze(-1), degenerate.squeeze(-1)


class Estimate(TensorDictModuleBase):
    """Write the weighted-mean state estimate ``sum_i w_t^i x_t^i`` ``(B, d_x)``.

    Args:
        candidates_key: the weighted candidate particles' key.
        estimate_key: where the estimate is written.
    """

    def __init__(self, candidates_key: str = "candidates", estimate_key: str = "estimate") -> None:
        super().__init__()
        self.x_key, self.log_weight_key = (candidates_key, "x"), (candidates_key, "log_weight")
        self.estimate_key = estimate_key
        self.in_keys = [self.x_key, self.log_weight_key]
        self.out_keys = [estimate_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        estimate = weighted_mean(tensordict.get(self.log_weight_key), tensordict.get(self.x_key))
        set_computed(tensordict, self.estimate_key, estimate)
        return tensordict


def weighted_mean(log_weight: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``sum_i w^i x^i`` ``(B, d_x)`` from normalised log-weights ``(B, N)`` and particles ``(B, N, d_x)``.

    >>> weighted_mean(torch.log(torch.tensor([[0.25, 0.75]])), torch.tensor([[[0.0], [4.0]]])).tolist()
    [[3.0]]
    """
    weight = log_weight.exp().unsqueeze(-2)
    if x.dim() == 3:  # the product ``@`` reaches, without its reshaping dispatch around it
        return torch.bmm(weight, x).squeeze(-2)
    return (weight @ x).squeeze(-2)


def condition_on_label(
    x: torch.Tensor, log_weight: torch.Tensor, label: torch.Tensor, labelled: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """The cloud ``(x, log_weight)`` ``(B, N, d_x)``, ``(B, N)`` conditioned on exact labels.

    Each stream with ``labelled[b]`` has every particle set to ``label[b]`` (``(B, d_x)``) and
    uniform weights, the posterior of an exact label; the others are returned as they are.

    >>> x, log_weight = torch.zeros(2, 3, 1), torch.log(torch.tensor([[0.5, 0.3, 0.2]] * 2))
    >>> x, log_weight = condition_on_label(x, log_weight, torch.ones(2, 1), torch.tensor([True, False]))
    >>> x[..., 0].tolist(), [round(w, 4) for w in log_weight.exp()[0].tolist()]
    ([[1.0, 1.0, 1.0], [0.0, 0.0, 0.0]], [0.3333, 0.3333, 0.3333])
    """
    x = torch.where(labelled[:, None, None], label[:, None, :].expand_as(x), x)
    uniform = torch.full_like(log_weight, -math.log(log_weight.shape[-1]))
    return x, torch.where(labelled[:, None], uniform, log_weight)
