"""Resampling schemes and the resampling TensorDict module.

A *scheme* maps normalised log-weights ``(B, N)`` to ancestor indices
``(B, N)``. Schemes are registered by name with :func:`register_resampler`;
all of them invert the weights' CDF at ``N`` uniforms, which differ only in
how the uniforms are drawn (independent, stratified, one shared offset), so
they are vectorised over the batch and free of host synchronisation.

:class:`Resampler` applies a scheme to every leaf of the particle TensorDict
with one ``gather``, optionally only where the effective sample size (ESS)
falls below a fraction of ``N``, and optionally as *soft resampling* (a
differentiable option: indices are drawn from a mixture of the weights and
the uniform distribution and importance-corrected weights are kept, so
gradients flow through the weights). By default gradients flow through the
resampled particle values, never through the indices, as in the paper. With
``record_ancestor_log_prob`` (multinomial draws only) the resampler also writes
the log-probability of the drawn ancestor indices, which a score-function
(REINFORCE) term of the loss needs to account for the indices' dependence on the
weights (see :class:`~oldpf_td.objectives.OnlineELBOLoss`).

The ``ot`` scheme is not index-based: it *transports* the cloud to an equally weighted one by
entropy-regularised optimal transport (:mod:`~oldpf_td.modules.transport`), differentiable in
the particles and their weights. It is listed by :func:`resampler_names` beside the index-based
schemes (:func:`ancestor_schemes`) and takes its own options (``epsilon``, ``tolerance``,
``max_iterations``, ``scaling``, ``ot_gradient``); what needs ancestor indices (soft resampling,
the ancestors' log-probability, the ``stop_gradient`` and ``marginal`` gradients, the fused
step) is refused with it, by name.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from oldpf_td.modules.gradients import (
    CLOUD_DIAGONAL,
    CLOUD_KEEPING_MODES,
    CLOUD_LOG_WEIGHT,
    CLOUD_PARIS_STATISTIC,
    CLOUD_X,
    PARIS_STATISTIC,
    current_mode,
)
from oldpf_td.modules.tensordict_shortcuts import (
    any_on_host,
    host_reads_are_cheap,
    new_particles,
    set_computed,
)
from oldpf_td.modules.transport import OTOptions, transport_cloud

__all__ = [
    "ANCESTOR_LOG_PROB_KEY",
    "TRANSPORT_SCHEMES",
    "Resampler",
    "ancestor_schemes",
    "effective_sample_size",
    "gather_leaf",
    "get_resampler",
    "independent_schemes",
    "register_resampler",
    "resampler_names",
    "transport_resampler",
]

Scheme = Callable[[torch.Tensor], torch.Tensor]
_SCHEMES: dict[str, Scheme] = {}

#: Where :class:`Resampler` writes the ancestor indices' log-probability ``(B,)``.
ANCESTOR_LOG_PROB_KEY = "ancestor_log_prob"
#: The library's ESS threshold (:class:`Resampler`, :func:`~oldpf_td.modules.filter.build_filter`,
#: :func:`~oldpf_td.modules.nfdpf.nf_dpf`): resample a row once ``ESS < 0.5 N``.
DEFAULT_ESS_THRESHOLD = 0.5
_INDEPENDENT: set[str] = set()
#: The schemes that transport the cloud instead of drawing ancestor indices.
TRANSPORT_SCHEMES = ("ot",)


def register_resampler(name: str, independent_draws: bool = False) -> Callable[[Scheme], Scheme]:
    """Register a resampling scheme under ``name``.

    ``independent_draws`` declares that the scheme draws each ancestor index
    independently from the weights, so that the joint log-probability of the
    indices is ``sum_i log w_{a_i}`` (see :func:`independent_schemes`).

    Args:
        name: the scheme's name (:class:`Resampler`'s ``scheme``).
        independent_draws: whether each ancestor index is drawn independently (see above).

    >>> @register_resampler("first_only")
    ... def first_only(log_weight):
    ...     return torch.zeros_like(log_weight, dtype=torch.long)
    >>> "first_only" in resampler_names()
    True
    """

    if name in TRANSPORT_SCHEMES:
        raise ValueError(f"{name!r} is the name of a transport resampler; register the scheme under another")

    def decorate(fn: Scheme) -> Scheme:
        _SCHEMES[name] = fn
        if independent_draws:
            _INDEPENDENT.add(name)
        else:
            _INDEPENDENT.discard(name)
        return fn

    return decorate


def resampler_names() -> list[str]:
    """Names of the schemes a :class:`Resampler` accepts: the registered index-based ones and
    the transport ones (:data:`TRANSPORT_SCHEMES`).

    >>> "ot" in resampler_names(), "ot" in ancestor_schemes()
    (True, False)
    """
    return sorted({*_SCHEMES, *TRANSPORT_SCHEMES})


def ancestor_schemes() -> list[str]:
    """Names of the registered schemes that draw ancestor indices (all but the transport ones).

    >>> "systematic" in ancestor_schemes()
    True
    """
    return sorted(set(_SCHEMES) - set(TRANSPORT_SCHEMES))


def independent_schemes() -> list[str]:
    """Names of the schemes that draw ancestors independently from the weights.

    >>> "multinomial" in independent_schemes(), "systematic" in independent_schemes()
    (True, False)
    """
    return sorted(_INDEPENDENT)


def get_resampler(name: str) -> Scheme:
    """The scheme registered under ``name``; a ``ValueError`` lists the known ones.

    >>> get_resampler("systematic") is systematic
    True
    """
    if name in TRANSPORT_SCHEMES:
        raise ValueError(
            f"the {name!r} resampler transports the cloud and draws no ancestor indices: "
            f"use Resampler({name!r}, ...)"
        )
    try:
        return _SCHEMES[name]
    except KeyError:
        raise ValueError(f"unknown resampler {name!r}; known: {resampler_names()}") from None


def effective_sample_size(log_weight: torch.Tensor) -> torch.Tensor:
    """``1 / sum_i w_i**2`` of the normalised weights, from log-weights ``(..., N)``.

    >>> effective_sample_size(torch.zeros(1, 4)).tolist()
    [4.0]
    """
    return _ess_of(torch.softmax(log_weight, -1))


def _ess_of(weight: torch.Tensor) -> torch.Tensor:
    """:func:`effective_sample_size` from the normalised weights ``softmax(log_weight)``."""
    return weight.square().sum(-1).reciprocal()


def _invert_cdf(
    log_weight: torch.Tensor, uniforms: torch.Tensor, weight: torch.Tensor | None = None
) -> torch.Tensor:
    """The indices of ``uniforms`` in the CDF of ``softmax(log_weight)``; ``weight``: that
    softmax where the caller has it already (the same values: it is not computed again)."""
    if weight is None:
        weight = torch.softmax(log_weight.detach(), -1)
    elif weight.requires_grad:
        weight = weight.detach()
    cdf = torch.cumsum(weight, -1)
    cdf = cdf / cdf[..., -1:]
    index = torch.searchsorted(cdf, uniforms, right=True)
    return index.clamp_(max=log_weight.shape[-1] - 1)


def _uniforms(log_weight: torch.Tensor, shape_last: int) -> torch.Tensor:
    return torch.rand(*log_weight.shape[:-1], shape_last, device=log_weight.device, dtype=log_weight.dtype)


@register_resampler("multinomial", independent_draws=True)
def multinomial(log_weight: torch.Tensor) -> torch.Tensor:
    """Independent draws from the weights."""
    return _invert_cdf(log_weight, _uniforms(log_weight, log_weight.shape[-1]))


def _grid(log_weight: torch.Tensor) -> torch.Tensor:
    n = log_weight.shape[-1]
    return torch.arange(n, device=log_weight.device, dtype=log_weight.dtype)


@register_resampler("stratified")
def stratified(log_weight: torch.Tensor) -> torch.Tensor:
    """One uniform in each of ``N`` equal strata of ``[0, 1)``."""
    n = log_weight.shape[-1]
    return _invert_cdf(log_weight, (_grid(log_weight) + _uniforms(log_weight, n)) / n)


@register_resampler("systematic")
def systematic(log_weight: torch.Tensor) -> torch.Tensor:
    """One shared uniform offset on a regular grid of ``N`` points."""
    n = log_weight.shape[-1]
    return _invert_cdf(log_weight, (_grid(log_weight) + _uniforms(log_weight, 1)) / n)


#: The built-in schemes that draw their uniforms before inverting the CDF: scheme ->
#: ``(uniforms(log_weight), points(log_weight, uniforms))``, the scheme being
#: ``_invert_cdf(log_weight, points(log_weight, uniforms(log_weight)))``.
_SPLIT_SCHEMES: dict[Scheme, tuple[Callable, Callable]] = {
    multinomial: (lambda lw: _uniforms(lw, lw.shape[-1]), lambda lw, u: u),
    stratified: (lambda lw: _uniforms(lw, lw.shape[-1]), lambda lw, u: (_grid(lw) + u) / lw.shape[-1]),
    systematic: (lambda lw: _uniforms(lw, 1), lambda lw, u: (_grid(lw) + u) / lw.shape[-1]),
}


def scheme_indices(
    scheme: Scheme,
    log_weight: torch.Tensor,
    due: torch.Tensor | None = None,
    none_when_kept: bool = False,
    weight: torch.Tensor | None = None,
) -> torch.Tensor | None:
    """``scheme(log_weight)``, the ancestor indices ``(B, N)``, computed only where ``due``.

    Under ESS-adaptive resampling most rows of most steps keep their particles, and the
    inverse CDF (``cumsum`` and ``searchsorted`` over ``N``) is most of a scheme's cost. For the
    built-in ``multinomial``, ``stratified`` and ``systematic`` schemes on the CPU (eager), the
    uniforms are drawn for every row as the scheme draws them, so the random stream is the
    same, and the CDF is inverted only for the rows ``due`` ``(B,)`` marks (none at all in a
    step where no row resamples): the indices of those rows equal the scheme's to the bit;
    the other rows get their own index (``0 .. N-1``), which the resampler keeps anyway.
    Inside ``torch.compile`` (with ``due``) the built-in schemes draw their uniforms in the same
    way and invert the CDF on every row only where some row is due, through ``torch.cond`` (a
    branch of the graph, no graph break; else the identity indices). Anything else
    (``due=None``, another scheme, another device eager) runs ``scheme`` on every row.

    Args:
        scheme: a registered scheme.
        log_weight: the sampling log-weights ``(B, N)``.
        due: the rows that resample, or ``None`` (all of them).
        none_when_kept: return ``None`` instead of the identity indices in a step where no row
            is due (where the rows are split as above; the uniforms are drawn all the same), so
            that the caller skips the gather and keeps the candidates as they are.
        weight: ``softmax(log_weight, -1)`` where the caller has computed it (the ESS's weights):
            a built-in scheme's CDF is then summed from it instead of computing it again (the
            same values, so the same indices); ignored by any other scheme.

    >>> log_weight = torch.log_softmax(torch.randn(3, 5), -1)
    >>> state = torch.get_rng_state()
    >>> full = systematic(log_weight)
    >>> torch.set_rng_state(state)
    >>> some = scheme_indices(systematic, log_weight, torch.tensor([True, False, True]))
    >>> torch.equal(some[[0, 2]], full[[0, 2]]), some[1].tolist()
    (True, [0, 1, 2, 3, 4])
    >>> print(scheme_indices(systematic, log_weight, torch.zeros(3, dtype=torch.bool), none_when_kept=True))
    None
    """
    parts = _SPLIT_SCHEMES.get(scheme)
    if parts is None:
        return scheme(log_weight)
    uniforms, points = parts
    if due is not None and torch.compiler.is_compiling():
        return _inverted_if_any_due(log_weight, points(log_weight, uniforms(log_weight)), due, weight)
    if due is None or not host_reads_are_cheap(log_weight):
        if weight is None:
            return scheme(log_weight)
        return _invert_cdf(log_weight, points(log_weight, uniforms(log_weight)), weight)
    drawn = uniforms(log_weight)
    if due.numel() == 1 and bool(due):  # one stream, due: no rows to find
        return _invert_cdf(log_weight, points(log_weight, drawn), weight)
    if none_when_kept and not any_on_host(due):
        return None
    rows = due.nonzero().squeeze(-1)
    if rows.numel() == due.numel():
        return _invert_cdf(log_weight, points(log_weight, drawn), weight)
    index = torch.arange(log_weight.shape[-1]).expand(log_weight.shape).clone()
    if rows.numel():
        subset = log_weight[rows]
        subset_weight = None if weight is None else weight[rows]
        index[rows] = _invert_cdf(subset, points(subset, drawn[rows]), subset_weight)
    return index


def _inverted_if_any_due(
    log_weight: torch.Tensor, points: torch.Tensor, due: torch.Tensor, weight: torch.Tensor | None
) -> torch.Tensor:
    """Inside ``torch.compile``: the CDF inverted at ``points`` on every row if any row is due,
    else the identity indices, through ``torch.cond`` (a branch the graph keeps: a step where no
    row resamples skips the inversion, as an eager one does, without a graph break)."""
    if weight is None:
        weight = torch.softmax(log_weight.detach(), -1)
    operands = (log_weight.detach(), points.detach(), weight.detach())
    return torch.cond(due.any(), _invert_all, _identity_index, operands)


def _invert_all(log_weight: torch.Tensor, points: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    return _invert_cdf(log_weight, points, weight)


def _identity_index(log_weight: torch.Tensor, points: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    n = log_weight.shape[-1]
    return torch.arange(n, device=log_weight.device).expand(log_weight.shape).clone()


@register_resampler("residual")
def residual(log_weight: torch.Tensor) -> torch.Tensor:
    """``floor(N w_i)`` copies of each particle, the rest drawn multinomially."""
    n = log_weight.shape[-1]
    expected = torch.softmax(log_weight.detach(), -1) * n
    copies = torch.floor(expected)
    taken = torch.cumsum(copies, -1)
    slots = _grid(log_weight).expand_as(expected).contiguous()
    deterministic = torch.searchsorted(taken, slots, right=True).clamp_(max=n - 1)
    remainder = (expected - copies).clamp_min(0.0)
    remainder_log = torch.log(remainder + (remainder.sum(-1, keepdim=True) == 0))
    random = _invert_cdf(remainder_log, _uniforms(log_weight, n))
    return torch.where(slots < taken[..., -1:], deterministic, random)


class Resampler(TensorDictModuleBase):
    """Resample the particle TensorDict: one gather over all of its leaves.

    Reads the candidate particles (a TensorDict of batch ``[B, N]`` holding
    ``log_weight``, normalised, and any per-particle state); writes the
    resampled particles, the ESS before resampling and a resampled flag.

    Args:
        scheme: a registered scheme name (see :func:`resampler_names`).
        ess_threshold: resample a row when ``ESS < ess_threshold * N``; ``>= 1``
            resamples at every step, ``0`` never. The default, :data:`DEFAULT_ESS_THRESHOLD`
            (``0.5``), is the standard adaptive choice: resampling adds Monte Carlo noise, so
            it is done only once the weights have degenerated to half the particles' worth.
            The paper's experiments resample every step (``1.0``), set in their own config
            (``configs/filter/nf.yaml``).
        soft_alpha: if set (in ``(0, 1]``), soft resampling with mixture weight
            ``alpha`` on the particle weights (differentiable through weights).
        in_key: the candidate particles' key.
        out_key: the resampled particles' key.
        ess_key: where the ESS ``(B,)`` is written.
        resampled_key: where the flag ``(B,)`` is written.
        record_ancestor_log_prob: also write ``ancestor_log_prob`` ``(B,)``, the
            log-probability ``sum_i log q(a_i)`` of the drawn ancestor indices under
            the sampling weights ``q`` (with gradient; ``0`` for a row that was not
            resampled). Needs independent draws: the ``multinomial`` scheme.
        epsilon: ``ot`` only: the entropic regularisation (default 0.5; see
            :class:`~oldpf_td.modules.transport.OTOptions`, which gives the defaults of the
            next four too).
        tolerance: ``ot`` only: the Sinkhorn iterations' tolerance on the column marginal.
        max_iterations: ``ot`` only: the cap on Sinkhorn iterations.
        scaling: ``ot`` only: the cost's per-row scale (``std``, ``diameter``, ``none`` or
            ``per_coordinate``).
        ot_gradient: ``ot`` only: ``autograd`` (through the iterations) or ``implicit``.

    With ``ot`` every leaf of the particle state but ``log_weight`` is transported by the plan
    computed on ``x`` (each must be a floating-point tensor); a row that does not resample keeps
    its particles as they are.

    >>> from tensordict import TensorDict
    >>> td = TensorDict({"candidates": TensorDict({"x": torch.randn(2, 5, 3),
    ...     "log_weight": torch.log_softmax(torch.randn(2, 5), -1)}, [2, 5])}, [2])
    >>> out = Resampler("systematic", ess_threshold=1.0)(td)  # every step
    >>> out["particles", "x"].shape, out["resampled"].tolist()
    (torch.Size([2, 5, 3]), [True, True])
    >>> Resampler("systematic").ess_threshold  # the default: adaptive
    0.5
    >>> moved = Resampler("ot", ess_threshold=1.0, epsilon=0.5)(td)["particles"]  # transported
    >>> torch.allclose(moved["log_weight"], torch.full((2, 5), -math.log(5))), moved["x"].shape
    (True, torch.Size([2, 5, 3]))
    """

    #: The transport options (``ot``), ``None`` for an index-based scheme (a class default too,
    #: for resamplers pickled before the attribute).
    transport: OTOptions | None = None

    def __init__(
        self,
        scheme: str = "systematic",
        ess_threshold: float = DEFAULT_ESS_THRESHOLD,
        soft_alpha: float | None = None,
        in_key: str = "candidates",
        out_key: str = "particles",
        ess_key: str = "ess",
        resampled_key: str = "resampled",
        record_ancestor_log_prob: bool = False,
        epsilon: float | None = None,
        tolerance: float | None = None,
        max_iterations: int | None = None,
        scaling: str | None = None,
        ot_gradient: str | None = None,
    ) -> None:
        super().__init__()
        ot_given = {
            "epsilon": epsilon,
            "tolerance": tolerance,
            "max_iterations": max_iterations,
            "scaling": scaling,
            "gradient": ot_gradient,
        }
        self.transport = _transport_options(scheme, soft_alpha, ot_given)
        if record_ancestor_log_prob and scheme not in _INDEPENDENT:
            raise ValueError(
                "record_ancestor_log_prob needs a scheme with independent ancestor draws "
                f"({independent_schemes()}), got {scheme!r}"
            )
        self.record_ancestor_log_prob = record_ancestor_log_prob
        self.scheme_name = scheme
        self.scheme = None if self.transport is not None else get_resampler(scheme)
        if not ess_threshold >= 0.0:
            raise ValueError(f"ess_threshold must be >= 0, got {ess_threshold}")
        if soft_alpha is not None and not 0.0 < soft_alpha <= 1.0:
            raise ValueError(f"soft_alpha must lie in (0, 1], got {soft_alpha}")
        self.ess_threshold = float(ess_threshold)
        self.soft_alpha = soft_alpha
        self.in_key, self.out_key = in_key, out_key
        self.ess_key, self.resampled_key = ess_key, resampled_key
        self.in_keys = [(in_key, "log_weight")]
        self.out_keys = [out_key, ess_key, resampled_key]
        if record_ancestor_log_prob:
            self.out_keys.append(ANCESTOR_LOG_PROB_KEY)

    def _sampling_log_weight(self, log_weight: torch.Tensor) -> torch.Tensor:
        alpha = self.soft_alpha
        if alpha is None or alpha == 1.0:
            return log_weight
        uniform = torch.full_like(log_weight, math.log1p(-alpha) - math.log(log_weight.shape[-1]))
        return torch.logaddexp(log_weight + math.log(alpha), uniform)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        particles = tensordict.get(self.in_key)
        log_weight = particles.get("log_weight")
        mode = current_mode()
        if self.transport is not None:
            return self._transport_forward(tensordict, particles, log_weight, mode)
        ess, index, new_log_weight, resampled, ancestor_log_prob = self.draw(log_weight, mode)
        set_computed(tensordict, self.ess_key, ess)
        if index is None:
            tensordict.set(self.out_key, particles)
        else:
            resampled_particles = _gather_particles(particles, index, new_log_weight)
            if mode in CLOUD_KEEPING_MODES:
                _keep_cloud(resampled_particles, particles, resampled, self.soft_alpha)
            tensordict.set(self.out_key, resampled_particles)
        set_computed(tensordict, self.resampled_key, resampled)
        if ancestor_log_prob is not None:
            set_computed(tensordict, ANCESTOR_LOG_PROB_KEY, ancestor_log_prob)
        return tensordict

    def draw(
        self, log_weight: torch.Tensor, mode: str, ess: bool = True
    ) -> tuple[torch.Tensor | None, torch.Tensor | None, torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """The resampling step on plain tensors, up to the gather of the particles.

        Args:
            log_weight: the candidates' normalised log-weights ``(B, N)``.
            mode: the resampling gradient mode (:func:`~oldpf_td.modules.gradients.current_mode`).
            ess: compute the ESS even where the resampling does not need it (``ess_threshold
                >= 1``); without it the first value is then ``None``.

        Returns:
            ``(ess, index, log_weight, resampled, ancestor_log_prob)``: the ESS ``(B,)``; the
            ancestor indices ``(B, N)``, or ``None`` where nothing is resampled (``ess_threshold
            <= 0``, or an ESS-adaptive step on the CPU where no row is due, outside the
            ``marginal`` gradient: the candidates are the new particles as they are, which is
            what the gather of the identity indices would give); the new log-weights; the
            ``(B,)`` flag; the ancestors' log-probability ``(B,)`` with
            ``record_ancestor_log_prob``, else ``None``.
        """
        if self.transport is not None:
            raise ValueError(
                f"the {self.scheme_name!r} resampler transports the cloud: it draws no ancestor indices"
            )
        n = log_weight.shape[-1]
        threshold = self.ess_threshold
        weight = torch.softmax(log_weight, -1) if ess or threshold < 1.0 else None
        ess_value = None if weight is None else _ess_of(weight)
        record = self.record_ancestor_log_prob
        if threshold <= 0.0:
            resampled = torch.zeros_like(ess_value, dtype=torch.bool)
            return ess_value, None, log_weight, resampled, torch.zeros_like(ess_value) if record else None
        sampling_log_weight = self._sampling_log_weight(log_weight)
        due = None if threshold >= 1.0 else ess_value < threshold * n
        # A step where no row resamples keeps its candidates without a gather (the marginal
        # gradient's cloud record is written by the resampled branch, so it takes that).
        index = scheme_indices(
            self.scheme,
            sampling_log_weight,
            due,
            none_when_kept=mode != "marginal",
            weight=weight if sampling_log_weight is log_weight else None,
        )
        if index is None:
            return ess_value, None, log_weight, due, torch.zeros_like(ess_value) if record else None
        if self.soft_alpha is None:
            new_log_weight = torch.full_like(log_weight, -math.log(n))
        else:
            ratio = log_weight.gather(-1, index) - sampling_log_weight.gather(-1, index)
            new_log_weight = ratio - torch.logsumexp(ratio, -1, keepdim=True)
        if threshold >= 1.0:
            resampled = torch.ones(log_weight.shape[:-1], dtype=torch.bool, device=log_weight.device)
        else:
            resampled = due
            keep = torch.arange(n, device=index.device).expand_as(index)
            index = torch.where(resampled.unsqueeze(-1), index, keep)
            new_log_weight = torch.where(resampled.unsqueeze(-1), new_log_weight, log_weight)
        ancestor_log_prob = None
        if record:
            drawn = sampling_log_weight.gather(-1, index).sum(-1)
            ancestor_log_prob = torch.where(resampled, drawn, 0.0)
        if mode == "stop_gradient":
            # Each resampled particle carries its ancestor's factor w_a / stop_grad(w_a).
            ancestor = log_weight.gather(-1, index)
            carried = new_log_weight.detach() + ancestor - ancestor.detach()
            new_log_weight = torch.where(resampled.unsqueeze(-1), carried, log_weight)
        return ess_value, index, new_log_weight, resampled, ancestor_log_prob

    def _transport_forward(
        self, tensordict: TensorDictBase, particles: TensorDictBase, log_weight: torch.Tensor, mode: str
    ) -> TensorDictBase:
        """The ``ot`` scheme's step: the rows that resample get the transported cloud."""
        if mode != "values":
            raise ValueError(
                f"the resampling gradient {mode!r} needs ancestor indices; the {self.scheme_name!r} "
                "resampler transports the cloud (differentiate it with the default 'values')"
            )
        n = log_weight.shape[-1]
        ess = effective_sample_size(log_weight)
        set_computed(tensordict, self.ess_key, ess)
        leaves = _transportable_leaves(particles)  # refused whether or not a row resamples
        every = self.ess_threshold >= 1.0
        resampled = torch.full_like(ess, every, dtype=torch.bool) if every else ess < self.ess_threshold * n
        set_computed(tensordict, self.resampled_key, resampled)
        if not every and not bool(resampled.any()):  # no row resamples: no transport to pay for
            tensordict.set(self.out_key, particles)
            return tensordict
        moved = transport_cloud(leaves, log_weight, self.transport)
        uniform = torch.full_like(log_weight, -math.log(n))
        if not every:
            moved = {key: _where_rows(resampled, value, leaves[key]) for key, value in moved.items()}
            uniform = torch.where(resampled.unsqueeze(-1), uniform, log_weight)
        out = TensorDict({}, batch_size=particles.batch_size, device=particles.device)
        for key, value in moved.items():
            out.set(key, value)
        out.set("log_weight", uniform)
        tensordict.set(self.out_key, out)
        return tensordict


def transport_resampler(module: torch.nn.Module) -> str | None:
    """The scheme name of a transport :class:`Resampler` in ``module`` (a filter, a step), or ``None``.

    >>> transport_resampler(Resampler("ot")), transport_resampler(Resampler("systematic"))
    ('ot', None)
    """
    for part in module.modules():
        if isinstance(part, Resampler) and part.transport is not None:
            return part.scheme_name
    return None


def _transport_options(scheme: str, soft_alpha: float | None, given: dict[str, object]) -> OTOptions | None:
    """The transport options of ``scheme`` (``None`` for an index-based one, which takes none)."""
    named = {key: value for key, value in given.items() if value is not None}
    if scheme not in TRANSPORT_SCHEMES:
        if named:
            options = ["ot_gradient" if key == "gradient" else key for key in named]
            raise ValueError(
                f"{options} apply to the transport resamplers {list(TRANSPORT_SCHEMES)} only, not {scheme!r}"
            )
        return None
    if soft_alpha is not None:
        raise ValueError(f"soft_alpha draws ancestor indices; the {scheme!r} resampler transports the cloud")
    return OTOptions(**named)


def _transportable_leaves(particles: TensorDictBase) -> dict[str, torch.Tensor]:
    """The particle state's leaves but ``log_weight``, by key, each checked to be a floating-point
    tensor; ``x`` (the cost's leaf) must be among them."""
    leaves = {}
    for key, value in particles.items(include_nested=True, leaves_only=True):
        if key == "log_weight":
            continue
        if type(value) is not torch.Tensor or not value.is_floating_point():
            kind = value.dtype if isinstance(value, torch.Tensor) else type(value).__name__
            raise ValueError(
                f"ot resampling transports floating-point leaves only; the particle leaf {key!r} is {kind}"
            )
        leaves[key] = value
    if "x" not in leaves:
        raise ValueError(
            "ot resampling computes its cost on the particle leaf 'x'; the particles have "
            f"{sorted(map(str, leaves))}"
        )
    return leaves


def _where_rows(rows: torch.Tensor, new: torch.Tensor, old: torch.Tensor) -> torch.Tensor:
    """``new`` in the rows ``rows`` ``(B,)`` of a leaf ``(B, N, ...)``, ``old`` (as it is) elsewhere."""
    return torch.where(rows.reshape(-1, *([1] * (new.dim() - 1))), new, old)


def _keep_cloud(
    resampled: TensorDictBase, cloud: TensorDictBase, rows: torch.Tensor, soft_alpha: float | None
) -> None:
    """The ``marginal`` and ``paris`` modes' record of the cloud before resampling (its weights
    with their gradient, and the ``paris`` statistic where the cloud has one) in the resampled
    particle state; rows not resampled use their own ancestors."""
    if soft_alpha is not None:
        raise ValueError("the marginal resampling gradient does not support soft resampling (soft_alpha)")
    x = cloud.get("x")
    resampled.set(CLOUD_X, x)
    resampled.set(CLOUD_LOG_WEIGHT, cloud.get("log_weight"))
    resampled.set(CLOUD_DIAGONAL, (~rows).unsqueeze(-1).expand(x.shape[:2]))
    if PARIS_STATISTIC in cloud.keys():
        resampled.set(CLOUD_PARIS_STATISTIC, cloud.get(PARIS_STATISTIC))


def gather_leaf(value: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``value`` ``(B, N, ...)`` at the ancestor indices ``(B, M)`` along its particle dimension.

    >>> gather_leaf(torch.tensor([[[1.0], [2.0]]]), torch.tensor([[1, 1, 0]])).tolist()
    [[[2.0], [2.0], [1.0]]]
    """
    expanded = index
    while expanded.dim() < value.dim():
        expanded = expanded.unsqueeze(-1)
    return torch.gather(value, 1, expanded.expand(*index.shape[:2], *value.shape[2:]))


def _gather_particles(
    particles: TensorDictBase, index: torch.Tensor, log_weight: torch.Tensor
) -> TensorDictBase:
    """``particles.gather(1, index)`` with ``log_weight`` replaced by the given one.

    For a plain ``TensorDict`` of tensors (the filter's particle state) each leaf
    but ``log_weight`` is gathered directly, as ``TensorDict.gather`` would (the
    index expanded over the leaf's trailing dimensions), skipping the gather of
    the weights that are replaced anyway and the generic dispatch.
    """
    if type(particles) is TensorDict and not any(name is not None for name in particles.names):
        source: dict[str, torch.Tensor] = {}
        for key, value in particles.items():
            if type(value) is not torch.Tensor:
                break  # a nested TensorDict or non-tensor data: the generic path
            if key == "log_weight":
                source[key] = log_weight
                continue
            source[key] = gather_leaf(value, index)
        else:
            return new_particles(source, index, particles.device)
    out = particles.gather(1, index)
    out.set("log_weight", log_weight)
    return out
