"""Entropy-regularised optimal transport resampling (Corenflos, Thornton, Deligiannidis and Doucet,
"Differentiable Particle Filtering via Entropy-Regularized Optimal Transport", ICML 2021).

The weighted cloud ``(x_i, w_i)`` is mapped to the equally weighted cloud
``x~_j = N sum_i P_ij x_i``, the barycentric projection of the regularised transport plan ``P``
between the weights ``w`` and the uniform ``1 / N``, for the cost
``C_ij = |x_i - x_j|^2 / s^2`` (``s`` a per-row scale of the cloud, see :data:`SCALINGS`). ``P``
minimises ``<P, C> + epsilon KL(P | w x 1/N)`` and is found by Sinkhorn iterations on the dual
potentials in log space (``logsumexp``, no underflow as ``epsilon -> 0``):

``f_i = -epsilon log sum_j exp(log(1/N) + (g_j - C_ij) / epsilon)``,
``g_j = -epsilon log sum_i exp(log w_i + (f_i - C_ij) / epsilon)``,

``P_ij = w_i / N exp((f_i + g_j - C_ij) / epsilon)``. The last update is the ``f`` one, so the
plan's rows sum to ``w`` to rounding: the new cloud's mean is the weighted mean of the old one,
exactly. The columns sum to ``1 / N`` up to the tolerance (the total-variation error of the
column marginal, at which the iterations stop).

The map is differentiable in the particles and their weights. Gradients go either through the
unrolled iterations (``gradient="autograd"``: memory ``O(iterations B N^2)``) or by implicit
differentiation of the converged fixed point (``gradient="implicit"``: the forward iterations
keep no graph; the backward pass iterates the adjoint fixed point with the same tolerance and cap,
memory ``O(B N^2)``).

The transport is biased: the new cloud is contracted towards the weighted mean (its spread shrinks
as ``epsilon`` grows; ``epsilon -> 0`` gives the exact OT map, and ``epsilon -> inf`` puts every
particle at the weighted mean). For the bias of a bootstrap filter's log-likelihood as a function
of ``epsilon``, measured on the linear Gaussian model, see ``docs/resampling.md``.

>>> x = torch.tensor([[[0.0], [1.0], [2.0]]], dtype=torch.float64)
>>> log_weight = torch.log(torch.tensor([[0.2, 0.3, 0.5]], dtype=torch.float64))
>>> new = transport_cloud({"x": x}, log_weight, OTOptions(epsilon=0.1, scaling="none"))
>>> round(new["x"].mean(1).item(), 12)  # the weighted mean 0.3 * 1 + 0.5 * 2, kept
1.3
>>> new["x"].flatten().round(decimals=2).tolist()  # near the exact map: quantiles of the weights
[0.4, 1.5, 2.0]
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping
from dataclasses import dataclass

import torch

__all__ = [
    "OT_GRADIENTS",
    "SCALINGS",
    "OTOptions",
    "sinkhorn_log_plan",
    "transport_cloud",
]

#: Per-row scales ``s`` of the cost ``|x_i - x_j|^2 / s^2``: ``std`` (``s^2`` the trace of the
#: weighted covariance of ``x``), ``diameter`` (``s`` the largest distance between two particles),
#: ``none`` (``s = 1``), or ``per_coordinate``: each coordinate ``k`` divided by its own scale,
#: ``C_ij = sum_k (x_ik - x_jk)^2 / (d s_k^2)`` with ``s_k`` the *unweighted* standard deviation
#: of coordinate ``k`` over the particles (for coordinates in different units, and for weights
#: that degenerate: the weighted spread of ``std`` then collapses while far particles stay far).
#: A row (a coordinate) whose particles all coincide has a zero cost whatever ``s``.
SCALINGS = ("std", "diameter", "none", "per_coordinate")
#: How the plan is differentiated: through the unrolled iterations, or implicitly at the fixed point.
OT_GRADIENTS = ("autograd", "implicit")


@dataclass(frozen=True)
class OTOptions:
    """The options of the OT resampler.

    Args:
        epsilon: the entropic regularisation ``> 0``, in units of the scaled cost.
        tolerance: stop when every row's column marginal is within this total variation of
            uniform (``> 0``).
        max_iterations: the cap on Sinkhorn iterations (``>= 1``); a row not converged by then
            gives a warning.
        scaling: the cost's per-row scale, one of :data:`SCALINGS`.
        gradient: one of :data:`OT_GRADIENTS`.

    >>> OTOptions(epsilon=0.0)
    Traceback (most recent call last):
        ...
    ValueError: ot epsilon must be a float > 0, got 0.0
    """

    epsilon: float = 0.5
    tolerance: float = 1e-3
    max_iterations: int = 100
    scaling: str = "std"
    gradient: str = "autograd"

    def __post_init__(self) -> None:
        for name in ("epsilon", "tolerance"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
                raise ValueError(f"ot {name} must be a float > 0, got {value!r}")
            if not math.isfinite(value):
                raise ValueError(f"ot {name} must be finite, got {value!r}")
        cap = self.max_iterations
        if isinstance(cap, bool) or not isinstance(cap, int) or cap < 1:
            raise ValueError(f"ot max_iterations must be an integer >= 1, got {cap!r}")
        if self.scaling not in SCALINGS:
            raise ValueError(f"ot scaling must be one of {list(SCALINGS)}, got {self.scaling!r}")
        if self.gradient not in OT_GRADIENTS:
            raise ValueError(f"ot gradient must be one of {list(OT_GRADIENTS)}, got {self.gradient!r}")


def _pairwise_cost(x: torch.Tensor, log_weight: torch.Tensor, scaling: str) -> torch.Tensor:
    """``|x_i - x_j|^2 / s^2`` ``(B, N, N)`` for ``x`` ``(B, N, d)``, ``s`` as ``scaling`` says."""
    if scaling == "per_coordinate":
        variance = x.var(1, unbiased=False, keepdim=True) * x.shape[-1]
        x = x / torch.where(variance > 0, variance, torch.ones_like(variance)).sqrt()
        scaling = "none"
    difference = x.unsqueeze(2) - x.unsqueeze(1)
    squared = difference.square().sum(-1)
    if scaling == "none":
        return squared
    if scaling == "std":
        weight = log_weight.exp().unsqueeze(-1)
        mean = (weight * x).sum(1, keepdim=True)
        scale = (weight * (x - mean).square()).sum((1, 2))
    else:
        scale = squared.flatten(1).amax(1)
    # A zero scale means a zero cost: any divisor leaves it zero.
    scale = torch.where(scale > 0, scale, torch.ones_like(scale))
    return squared / scale[:, None, None]


def _update_f(g: torch.Tensor, log_kernel: torch.Tensor, log_b: torch.Tensor, epsilon: float) -> torch.Tensor:
    """The ``f`` potential ``(B, N)`` that makes the plan's rows sum to the weights, given ``g``
    (``log_kernel = -C / epsilon``)."""
    return -epsilon * torch.logsumexp(log_kernel + (log_b + g / epsilon).unsqueeze(1), -1)


def _update_g(f: torch.Tensor, log_kernel: torch.Tensor, log_a: torch.Tensor, epsilon: float) -> torch.Tensor:
    """The ``g`` potential ``(B, N)`` that makes the plan's columns uniform, given ``f``."""
    return -epsilon * torch.logsumexp(log_kernel + (log_a + f / epsilon).unsqueeze(-1), 1)


def _sweep(
    g: torch.Tensor, log_kernel: torch.Tensor, log_a: torch.Tensor, log_b: torch.Tensor, epsilon: float
):
    """One Sinkhorn iteration from ``g``: the new ``g``."""
    return _update_g(_update_f(g, log_kernel, log_b, epsilon), log_kernel, log_a, epsilon)


def _iterate(
    g: torch.Tensor, log_kernel: torch.Tensor, log_a: torch.Tensor, log_b: torch.Tensor, options: OTOptions
) -> torch.Tensor:
    """Sinkhorn iterations from ``g`` until every row's column marginal is within the tolerance
    (converged rows are frozen, so a row's result does not depend on the others) or the cap."""
    epsilon = options.epsilon
    active = torch.ones(g.shape[0], dtype=torch.bool, device=g.device)
    for _ in range(options.max_iterations):
        g_new = _sweep(g, log_kernel, log_a, log_b, epsilon)
        with torch.no_grad():  # the plan of (f(g), g) has columns b_j exp((g_j - g_new_j) / epsilon)
            error = (log_b.exp() * torch.expm1((g - g_new) / epsilon).abs()).sum(-1)
        g = torch.where(active.unsqueeze(-1), g_new, g)
        active = active & ~(error < options.tolerance)
        running, broken = torch.stack([active.any(), ~torch.isfinite(error).all()]).tolist()
        if broken:
            rows = (~torch.isfinite(error)).nonzero().flatten().tolist()
            raise ValueError(
                f"ot resampling: non-finite Sinkhorn potentials in rows {rows} (NaN or inf particles?)"
            )
        if not running:
            return g
    warnings.warn(
        f"ot resampling: Sinkhorn did not reach tolerance={options.tolerance} in "
        f"max_iterations={options.max_iterations} in some rows (their new particles carry "
        "column weights off 1 / N by more than the tolerance); raise max_iterations or epsilon",
        RuntimeWarning,
        stacklevel=4,
    )
    return g


class _ImplicitSinkhorn(torch.autograd.Function):
    """The converged ``g`` potential, differentiated implicitly: ``g = S(g; log_a, C)``, with
    ``S`` one Sinkhorn iteration, gives ``dL/dtheta = v^T dS/dtheta`` where ``v = dL/dg + v^T
    dS/dg``, solved by the same iteration (its Jacobian's eigenvalue 1, along ``g + c``, leaves
    the plan unchanged: the incoming gradient has no component there)."""

    @staticmethod
    def forward(ctx, log_a, cost, log_b, options):
        g = _iterate(torch.zeros_like(log_a), -cost / options.epsilon, log_a, log_b, options)
        ctx.save_for_backward(log_a, cost, log_b, g)
        ctx.options = options
        return g

    @staticmethod
    def backward(ctx, grad_g):
        log_a, cost, log_b, g = ctx.saved_tensors
        options = ctx.options
        with torch.enable_grad():
            log_a, cost, g = (t.detach().requires_grad_() for t in (log_a, cost, g))
            image = _sweep(g, -cost / options.epsilon, log_a, log_b, options.epsilon)
            v = _adjoint(image, g, grad_g, options)
            grad_log_a, grad_cost = torch.autograd.grad(image, (log_a, cost), v)
        return grad_log_a, grad_cost, None, None


def _adjoint(image: torch.Tensor, g: torch.Tensor, grad_g: torch.Tensor, options: OTOptions) -> torch.Tensor:
    """``v = grad_g + v^T d image / d g`` by fixed-point iteration, to the tolerance (relative to
    ``grad_g``) or the cap (with a warning)."""
    v = grad_g
    scale = grad_g.abs().sum(-1).amax()
    for _ in range(options.max_iterations):
        (pulled,) = torch.autograd.grad(image, g, v, retain_graph=True)
        v_new = grad_g + pulled
        change, v = (v_new - v).abs().sum(-1).amax(), v_new
        if not bool(change > options.tolerance * scale):
            return v
    warnings.warn(
        f"ot resampling: the implicit gradient's adjoint iterations did not reach tolerance="
        f"{options.tolerance} in max_iterations={options.max_iterations}",
        RuntimeWarning,
        stacklevel=2,
    )
    return v


def sinkhorn_log_plan(cost: torch.Tensor, log_weight: torch.Tensor, options: OTOptions) -> torch.Tensor:
    """The log of the regularised transport plan ``(B, N, N)`` from the weights to ``1 / N``.

    Args:
        cost: ``(B, N, N)``, already scaled.
        log_weight: the normalised log-weights ``(B, N)`` (the rows' marginal).
        options: the regularisation, tolerance, cap and gradient (its ``scaling`` is unused here).

    >>> cost = torch.tensor([[[0.0, 1.0], [1.0, 0.0]]])
    >>> plan = sinkhorn_log_plan(cost, torch.log(torch.tensor([[0.5, 0.5]])), OTOptions(0.01))
    >>> plan.exp().round(decimals=3).tolist()
    [[[0.5, 0.0], [0.0, 0.5]]]
    """
    n = log_weight.shape[-1]
    log_b = torch.full_like(log_weight, -math.log(n))
    epsilon = options.epsilon
    log_kernel = -cost / epsilon
    if options.gradient == "implicit" and torch.is_grad_enabled():
        g = _ImplicitSinkhorn.apply(log_weight, cost, log_b, options)
    else:
        g = _iterate(torch.zeros_like(log_weight), log_kernel, log_weight, log_b, options)
    f = _update_f(g, log_kernel, log_b, epsilon)
    potentials = (f / epsilon + log_weight).unsqueeze(-1) + (g / epsilon + log_b).unsqueeze(1)
    return log_kernel + potentials


def transport_cloud(
    leaves: Mapping[str, torch.Tensor], log_weight: torch.Tensor, options: OTOptions, cost_key: str = "x"
) -> dict[str, torch.Tensor]:
    """Each leaf ``(B, N, ...)`` moved by the barycentric projection ``N P^T leaf`` of the plan.

    The cost is computed on ``leaves[cost_key]`` ``(B, N, d)``; every leaf, that one included,
    is transported by the same plan.

    Args:
        leaves: floating-point tensors ``(B, N, ...)`` by name (not the weights).
        log_weight: their normalised log-weights ``(B, N)``.
        options: see :class:`OTOptions`.
        cost_key: the leaf the cost is computed on.

    Returns:
        The transported leaves by name, their shapes and dtypes kept; the new cloud is equally
        weighted.

    >>> leaves = {"x": torch.randn(2, 4, 3), "h": torch.randn(2, 4, 5, 2)}
    >>> out = transport_cloud(leaves, torch.log_softmax(torch.randn(2, 4), -1), OTOptions())
    >>> out["x"].shape, out["h"].shape
    (torch.Size([2, 4, 3]), torch.Size([2, 4, 5, 2]))
    """
    x = leaves[cost_key]
    cost = _pairwise_cost(x.reshape(*x.shape[:2], -1), log_weight, options.scaling)
    plan = sinkhorn_log_plan(cost, log_weight, options).exp()
    n = log_weight.shape[-1]
    moved = {}
    for key, value in leaves.items():
        flat = value.reshape(*value.shape[:2], -1)
        moved[key] = (n * torch.bmm(plan.transpose(1, 2), flat)).reshape(value.shape)
    return moved
