"""The ``recursive`` resampling gradient: the score carried from window to window.

Within a window the ``marginal`` mode (:mod:`oldpf_td.modules.gradients`) differentiates the
log-evidence through the O(N^2) mixture ``g(y_t | x_t^i) sum_j W_{t-1}^j f(x_t^i | x_{t-1}^j) /
stop_grad(q-mixture)``, the weights ``W_{t-1}^j`` carrying their own gradient. Started from a
cloud whose weights have no gradient, that is the score of the window's log-evidence given the
cloud: truncated at the window. The recursive score of Poyiadjis, Doucet and Singh (2011) keeps,
per particle, ``J^j = d log W^j / d theta`` (a ``P``-vector over the flattened learnable
parameters; its ``W``-weighted mean is zero). Given back to the carried normalised log-weights
at the start of the next window, with their values unchanged,

    log W^j + sum_p (theta_p - stop_grad(theta_p)) J^j_p,

it makes the window's ``marginal`` gradient the full increment ``grad log p(y_window | y_past)``
of the score, and the increments over the windows add up to ``grad log p(y_{1:t})`` (the
Fisher identity through the marginal recursion), up to the parameters moving between windows
as online learning moves them (recursive maximum likelihood). Particles from the prior start
with ``J = 0``: the score of a learnable prior is not included.

At the end of each window :func:`log_weight_jacobian` computes the new ``J`` of the final
normalised log-weights (and of the ``cloud_log_weight`` of the cloud before the last
resampling, which the next mixture reads), the injected ones' dependence included. It is the
Jacobian of ``2 B N`` outputs in ``P`` parameters. Where ``P <= 2 B N`` (small models) it is
computed as ``P`` Jacobian-vector products by the double-backward trick: one reverse pass with
symbolic output weights ``u`` (``g(u) = J^T u``, ``create_graph``), then ``d g / d u`` along
each parameter direction, batched (``is_grads_batched``) in chunks: a cost that grows with
``P``, not with ``B N``. Where ``P > 2 B N`` (large networks) it is one reverse pass per
output element instead, batched the same way.

With an ensemble (:mod:`oldpf_td.modules.nets`), rows of member ``k`` depend on member ``k``'s
parameters only, so ``J`` holds each row's own member's parameters: ``P`` is the size of one
member, and one direction gives the derivatives of every member at once.

``J`` is stored in the carried particle TensorDict, under :data:`SCORE_LOG_WEIGHT` and
:data:`SCORE_CLOUD_LOG_WEIGHT` ``(B, N, P)`` each, so it is checkpointed with the particles:
``2 B N P`` floats carried from step to step, beside the ``B N (d_x + 1)`` of the particles.

>>> import torch
>>> from tensordict import TensorDict
>>> theta = torch.nn.Parameter(torch.tensor([2.0]))
>>> layout = ParameterLayout([theta])
>>> particles = TensorDict({"x": torch.zeros(1, 2, 1), "log_weight": torch.log(torch.tensor([[0.5, 0.5]])),
...     SCORE_LOG_WEIGHT: torch.tensor([[[1.0], [-1.0]]])}, [1, 2])
>>> scored = inject_score(particles, layout)
>>> SCORE_LOG_WEIGHT in scored.keys(), scored["log_weight"].exp().tolist()
(False, [[0.5, 0.5]])
>>> torch.autograd.grad(scored["log_weight"][0, 0], theta)[0].tolist()
[1.0]
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence

import torch
from tensordict import TensorDictBase

from oldpf_td.modules.gradients import CLOUD_LOG_WEIGHT

__all__ = [
    "JACOBIAN_METHODS",
    "SCORE_CLOUD_LOG_WEIGHT",
    "SCORE_LOG_WEIGHT",
    "ParameterLayout",
    "attach_score",
    "inject_score",
    "log_weight_jacobian",
]

#: The carried ``d log W / d theta`` ``(B, N, P)`` of the particles' normalised ``log_weight``.
SCORE_LOG_WEIGHT = "score_log_weight"
#: The same of the ``cloud_log_weight`` (the cloud before the last resampling).
SCORE_CLOUD_LOG_WEIGHT = "score_cloud_log_weight"
#: Each scored log-weight leaf and the leaf of its score.
SCORED_LEAVES = {"log_weight": SCORE_LOG_WEIGHT, CLOUD_LOG_WEIGHT: SCORE_CLOUD_LOG_WEIGHT}
#: Directions (parameters, or output elements) per batched pass of :func:`log_weight_jacobian`.
DIRECTIONS_PER_PASS = 64
#: The ways :func:`log_weight_jacobian` computes the Jacobian.
JACOBIAN_METHODS = ("auto", "forward", "reverse")


class ParameterLayout:
    """The learnable parameters flattened into one ``P``-vector per ensemble member.

    Args:
        parameters: the parameters, in a fixed order (those without ``requires_grad`` are left
            out), or ``(name, parameter)`` pairs (``named_parameters()``), the names for errors.
        ensemble_size: ``E`` members, each parameter stacked ``(E, ...)`` (``None``: shared).

    Raises:
        ValueError: with ``ensemble_size``, a parameter whose leading dimension is not ``E``.

    >>> layout = ParameterLayout([torch.nn.Parameter(torch.zeros(3, 2, 2))], ensemble_size=3)
    >>> layout.size, layout.members
    (4, 3)
    """

    def __init__(
        self,
        parameters: Iterable[torch.Tensor] | Iterable[tuple[str, torch.Tensor]],
        ensemble_size: int | None = None,
    ) -> None:
        named = [item if isinstance(item, tuple) else (str(i), item) for i, item in enumerate(parameters)]
        named = [(name, p) for name, p in named if p.requires_grad]
        self.parameters = [p for _, p in named]
        self.members = ensemble_size or 1
        self.ensemble = ensemble_size is not None
        for name, p in named:
            if self.ensemble and (p.dim() == 0 or p.shape[0] != self.members):
                raise ValueError(
                    f"resampling_gradient 'recursive' or 'paris' with ensemble_size={ensemble_size}: "
                    f"learnable parameter {name!r} has shape {tuple(p.shape)}, expected a leading dimension "
                    f"{ensemble_size} (one copy per member)"
                )
        self.sizes = [p.numel() // self.members for p in self.parameters]
        self.size = sum(self.sizes)

    def flat(self) -> torch.Tensor:
        """The parameters as ``(E, P)``, with their graph."""
        if not self.parameters:
            return torch.zeros(self.members, 0)
        return torch.cat([p.reshape(self.members, -1) for p in self.parameters], -1)

    def directions(self, start: int, stop: int) -> list[torch.Tensor]:
        """Unit tangents along the flat indices ``[start, stop)``, every member at once: per
        parameter ``(stop - start, *p.shape)``."""
        p_total = self.size
        dtype, device = self.parameters[0].dtype, self.parameters[0].device
        eye = torch.eye(p_total, dtype=dtype, device=device)[start:stop]
        tangents, offset = [], 0
        for p, size in zip(self.parameters, self.sizes, strict=True):
            block = eye[:, offset : offset + size]
            offset += size
            if self.ensemble:
                block = block.unsqueeze(1).expand(stop - start, self.members, size)
            tangents.append(block.reshape(stop - start, *p.shape))
        return tangents


def inject_score(
    particles: TensorDictBase, layout: ParameterLayout, leaves: Mapping[str, str] = SCORED_LEAVES
) -> TensorDictBase:
    """The carried particles with their scores given back as gradients of their log-weights.

    Each log-weight leaf with a score leaf (see :data:`SCORED_LEAVES`; ``leaves`` maps other
    leaves to their scores, as the ``paris`` statistics: :mod:`oldpf_td.modules.paris`) becomes
    ``log W + sum_p (theta_p - stop_grad(theta_p)) J_p`` (same values), and the score leaves
    are dropped (the filter never sees them). Particles without score leaves are returned as
    they are (``J = 0``: fresh from the prior, or carried from another mode).

    Args:
        particles: the carried particle state, batch ``[B, N]``.
        layout: the learnable parameters (``P`` of them per member).

    Raises:
        ValueError: a score leaf of another shape than ``(B, N, P)``, or not finite.

    >>> from tensordict import TensorDict
    >>> theta = torch.nn.Parameter(torch.tensor([0.5, 1.0]))
    >>> particles = TensorDict({"x": torch.zeros(1, 2, 1), "log_weight": torch.zeros(1, 2),
    ...     SCORE_LOG_WEIGHT: torch.tensor([[[1.0, 0.0], [0.0, 2.0]]])}, [1, 2])
    >>> scored = inject_score(particles, ParameterLayout([theta]))
    >>> torch.autograd.grad(scored["log_weight"].sum(), theta)[0].tolist()
    [1.0, 2.0]
    """
    present = [key for key in leaves.values() if key in particles.keys()]
    if not present:
        return particles
    batch, n = particles.batch_size
    if batch % layout.members:
        raise ValueError(
            f"particles: {batch} streams is not a multiple of the ensemble size {layout.members}"
        )
    theta = layout.flat()
    rows = (theta - theta.detach()).repeat_interleave(batch // layout.members, 0)
    out = particles.exclude(*present)
    for weight_key, score_key in leaves.items():
        if score_key not in present:
            continue
        score = _checked_score(particles.get(score_key), score_key, (batch, n, layout.size))
        out.set(weight_key, particles.get(weight_key) + (score @ rows.unsqueeze(-1)).squeeze(-1))
    return out


def _checked_score(score: torch.Tensor, key: str, expected: tuple[int, int, int]) -> torch.Tensor:
    """``score``, or a ``ValueError`` naming ``key`` when its shape is not ``expected`` or a value
    is not finite."""
    if tuple(score.shape) != expected:
        raise ValueError(
            f"particles {key!r}: expected shape {expected} (B, N, P learnable parameters per member), "
            f"got {tuple(score.shape)}"
        )
    if not bool(torch.isfinite(score).all()):
        raise ValueError(f"particles {key!r}: non-finite value in the carried score")
    return score


def log_weight_jacobian(
    outputs: Sequence[torch.Tensor], layout: ParameterLayout, method: str = "auto"
) -> list[torch.Tensor]:
    """``d outputs / d theta`` of each ``(B, N)`` output, as ``(B, N, P)``.

    The graph is kept (the loss's backward pass runs after). An output without a graph, or
    without a path to a parameter, has a zero Jacobian there.

    Args:
        outputs: tensors of shape ``(B, N)`` computed from ``layout.parameters``.
        layout: the learnable parameters; with an ensemble, rows of member ``k`` must depend
            on member ``k``'s parameters only, whose derivatives are returned.
        method: ``"forward"``: ``P`` Jacobian-vector products by double backward (the cost
            grows with ``P``); ``"reverse"``: one vector-Jacobian product per output element
            (the cost grows with the ``K`` elements, ``2 B N`` at a window's end); both batched
            (``is_grads_batched``, :data:`DIRECTIONS_PER_PASS` a pass). ``"auto"``: ``reverse``
            where ``K < P``, else ``forward``.

    Raises:
        ValueError: an unknown ``method``, or a non-finite Jacobian (a log-weight whose
            gradient is not defined).

    >>> theta = torch.nn.Parameter(torch.tensor([1.0, 2.0]))
    >>> out = torch.stack([theta[0] * theta[1], theta[1] ** 2]).reshape(1, 2)
    >>> log_weight_jacobian([out], ParameterLayout([theta]))[0].tolist()
    [[[2.0, 1.0], [0.0, 4.0]]]
    >>> log_weight_jacobian([out], ParameterLayout([theta]), "reverse")[0].tolist()
    [[[2.0, 1.0], [0.0, 4.0]]]
    """
    if method not in JACOBIAN_METHODS:
        raise ValueError(f"method: expected one of {list(JACOBIAN_METHODS)}, got {method!r}")
    jacobians = [o.new_zeros(*o.shape, layout.size) for o in outputs]
    live = [i for i, o in enumerate(outputs) if o.requires_grad]
    if not live or layout.size == 0:
        return jacobians
    elements = sum(outputs[i].numel() for i in live)
    reverse = method == "reverse" or (method == "auto" and elements < layout.size)
    compute = _reverse_jacobian if reverse else _forward_jacobian
    for i, jacobian in zip(live, compute([outputs[i] for i in live], layout), strict=True):
        if not bool(torch.isfinite(jacobian).all()):
            raise ValueError(
                "non-finite Jacobian d output / d theta of a carried leaf at the window end "
                "(resampling_gradient 'recursive': of a log_weight; 'paris': of a statistic)"
            )
        jacobians[i] = jacobian
    return jacobians


def _forward_jacobian(outputs: list[torch.Tensor], layout: ParameterLayout) -> list[torch.Tensor]:
    """Forward over reverse: ``g(u) = J^T u`` with ``create_graph``, then ``d g / d u`` along each
    parameter direction (every member's at once)."""
    jacobians = [o.new_zeros(*o.shape, layout.size) for o in outputs]
    weights = [torch.zeros_like(o, requires_grad=True) for o in outputs]
    vjp = torch.autograd.grad(outputs, layout.parameters, weights, create_graph=True, allow_unused=True)
    used = [k for k, g in enumerate(vjp) if g is not None and g.requires_grad]
    if not used:
        return jacobians
    for start in range(0, layout.size, DIRECTIONS_PER_PASS):
        stop = min(start + DIRECTIONS_PER_PASS, layout.size)
        tangents = layout.directions(start, stop)
        columns = torch.autograd.grad(
            [vjp[k] for k in used],
            weights,
            [tangents[k] for k in used],
            retain_graph=True,
            is_grads_batched=True,
            allow_unused=True,
        )
        for jacobian, column in zip(jacobians, columns, strict=True):
            if column is not None:
                jacobian[..., start:stop] = column.movedim(0, -1)
    return jacobians


def _reverse_jacobian(outputs: list[torch.Tensor], layout: ParameterLayout) -> list[torch.Tensor]:
    """One gradient per output element (batched), of its own member's parameters."""
    flat = torch.cat([o.reshape(-1) for o in outputs])
    members = torch.cat([_member_of_elements(o, layout.members) for o in outputs])
    out = flat.new_zeros(flat.numel(), layout.size)
    eye = torch.eye(flat.numel(), dtype=flat.dtype, device=flat.device)
    for start in range(0, flat.numel(), DIRECTIONS_PER_PASS):
        stop = min(start + DIRECTIONS_PER_PASS, flat.numel())
        grads = torch.autograd.grad(
            flat,
            layout.parameters,
            eye[start:stop],
            retain_graph=True,
            is_grads_batched=True,
            allow_unused=True,
        )
        out[start:stop] = _own_member(grads, layout, members[start:stop])
    parts = out.split([o.numel() for o in outputs])
    return [part.reshape(*o.shape, layout.size) for part, o in zip(parts, outputs, strict=True)]


def _own_member(
    grads: Sequence[torch.Tensor | None], layout: ParameterLayout, members: torch.Tensor
) -> torch.Tensor:
    """Batched gradients ``(K, *p.shape)`` (``None``: no path) cut to each row's member: ``(K, P)``."""
    rows = torch.arange(members.numel(), device=members.device)
    pieces = []
    for p, g in zip(layout.parameters, grads, strict=True):
        if g is None:
            g = p.new_zeros(members.numel(), *p.shape)
        pieces.append(g.reshape(members.numel(), layout.members, -1)[rows, members])
    return torch.cat(pieces, -1)


def _member_of_elements(output: torch.Tensor, members: int) -> torch.Tensor:
    """The ensemble member of each element of a ``(B, N)`` output, flattened: ``(B N,)``."""
    batch, n = output.shape
    member = torch.arange(batch, device=output.device) // (batch // members)
    return member.repeat_interleave(n)


def attach_score(
    particles: TensorDictBase,
    final: TensorDictBase,
    layout: ParameterLayout,
    leaves: Mapping[str, str] = SCORED_LEAVES,
) -> TensorDictBase:
    """``particles`` (the detached final state) with the scores of ``final``'s log-weight leaves.

    Args:
        particles: the carried state to return (detached), batch ``[B, N]``.
        final: the same state with its graph (the window's last particles).
        layout: the learnable parameters.
        leaves: each leaf to differentiate and the key of its score (default
            :data:`SCORED_LEAVES`).

    Without a graph (``torch.no_grad``) the scores are zero: parameters that do not learn
    carry no score.

    >>> from tensordict import TensorDict
    >>> theta = torch.nn.Parameter(torch.tensor([3.0]))
    >>> final = TensorDict({"x": torch.zeros(1, 2, 1),
    ...     "log_weight": torch.log_softmax(torch.stack([theta, -theta], -1), -1)}, [1, 2])
    >>> carried = attach_score(final.detach(), final, ParameterLayout([theta]))
    >>> [round(v, 4) for v in carried[SCORE_LOG_WEIGHT][0, :, 0].tolist()]
    [0.0049, -1.9951]
    """
    keys = [key for key in leaves if key in final.keys()]
    outputs = [final.get(key) for key in keys]
    if torch.is_grad_enabled():
        jacobians = log_weight_jacobian(outputs, layout)
    else:
        jacobians = [output.new_zeros(*output.shape, layout.size) for output in outputs]
    for key, jacobian in zip(keys, jacobians, strict=True):
        particles.set(leaves[key], jacobian.detach())
    return particles
