"""Optimisation helpers shared by pre-training and online learning: the optimiser, per-member
gradient clipping and the guard that stops a run at the first non-finite loss or gradient."""

from __future__ import annotations

import torch
from torch import nn

__all__ = [
    "NonFiniteError",
    "check_grad_clip",
    "clip_gradients",
    "decreasing_step",
    "guard_finite",
    "make_optimizer",
    "member_norms",
]


class NonFiniteError(FloatingPointError):
    """A loss, gradient or estimate became NaN or infinite; the message says where."""


def guard_finite(value: torch.Tensor, quantity: str, where: str) -> bool:
    """``True`` when ``value`` is finite; else raise :class:`NonFiniteError` naming it."""
    if bool(torch.isfinite(value).all()):
        return True
    raise NonFiniteError(f"non-finite {quantity} at {where}; the update was not applied")


def make_optimizer(
    params, name: str = "adamw", lr: float = 0.005, weight_decay: float = 0.01, fused: bool = False
) -> torch.optim.Optimizer:
    """An optimiser by name: ``adam`` or ``adamw`` (elementwise, so ensembles stay independent).

    The step runs as multi-tensor calls (``foreach``), the arithmetic every committed result
    was computed with; ``fused=True`` takes torch's fused step instead, one kernel for all the
    parameters: faster where the parameters are a few small tensors, as in the main job's filter
    (``benchmarks/pretrain_speed.py --converged``), equal to ``foreach`` to float tolerance, not
    to the bit.

    Args:
        params: the parameters (those without ``requires_grad`` are left out).
        name: ``adam`` or ``adamw``.
        lr: the learning rate.
        weight_decay: ``adamw``'s decoupled weight decay (``adam`` takes none).
        fused: torch's fused step instead of ``foreach`` (see above).

    >>> make_optimizer([nn.Parameter(torch.zeros(2))], "adam", lr=0.1).defaults["lr"]
    0.1
    >>> make_optimizer([nn.Parameter(torch.zeros(2))], fused=True).defaults["fused"]
    True
    """
    params = [p for p in params if p.requires_grad]
    kernel = {"fused": True} if fused else {"foreach": True}
    if name == "adam":
        return torch.optim.Adam(params, lr=lr, **kernel)
    if name == "adamw":
        return torch.optim.AdamW(params, lr=lr, weight_decay=weight_decay, **kernel)
    raise ValueError(f"unknown optimiser {name!r}; known: ['adam', 'adamw']")


def decreasing_step(
    optimizer: torch.optim.Optimizer, scale: float = 50.0, decay: float = 0.6
) -> torch.optim.lr_scheduler.LambdaLR:
    """The step ``lr (1 + k / scale) ** -decay`` after ``k`` scheduler steps: online maximum
    likelihood's schedule.

    A decay exponent in (0.5, 1] satisfies the Robbins-Monro conditions (the steps sum to
    infinity, their squares do not); with ``decay`` near 0.5 and the Polyak average of the
    iterates (:meth:`~oldpf_td.online.OnlineResult.averaged_parameters`) the average converges
    at the best rate. The defaults (with Adam at ``lr = 0.02``) are the LGSSM convergence study's
    (``docs/howto-learn-parameters.md``): the recommended schedule for the consistent gradient
    estimators (``stop_gradient``, ``marginal``, ``recursive``, ``paris``). Pass it as
    :class:`~oldpf_td.online.OnlineLearner`'s ``lr_scheduler``; it steps once per optimiser step.

    Args:
        optimizer: the optimiser whose learning rates decrease.
        scale: ``k0 > 0``, the number of steps over which the step stays near ``lr``.
        decay: the exponent, ``>= 0`` (0: a constant step).

    Raises:
        ValueError: a ``scale`` that is not positive or a negative ``decay``.

    >>> optimizer = torch.optim.Adam([nn.Parameter(torch.zeros(1))], lr=0.02)
    >>> schedule = decreasing_step(optimizer, scale=50.0, decay=0.6)
    >>> for _ in range(50):
    ...     optimizer.step()
    ...     schedule.step()
    >>> round(optimizer.param_groups[0]["lr"] / 0.02, 4)  # (1 + 50 / 50) ** -0.6
    0.6598
    """
    if not scale > 0:
        raise ValueError(f"scale: expected a positive number of steps, got {scale}")
    if not decay >= 0:
        raise ValueError(f"decay: expected an exponent >= 0, got {decay}")
    return torch.optim.lr_scheduler.LambdaLR(optimizer, lambda k: (1.0 + k / scale) ** -decay)


def check_grad_clip(grad_clip: float | None) -> None:
    """A non-positive max norm would flip the gradients in ``clip_grad_norm_`` (ascent)."""
    if grad_clip is not None and not grad_clip > 0:
        raise ValueError(f"grad_clip must be positive or None, got {grad_clip!r}")


def clip_gradients(
    parameters: list[nn.Parameter], max_norm: float | None, ensemble_size: int | None = None
) -> torch.Tensor:
    """The gradients' total norm before clipping; with ``max_norm``, scale them down to it.

    With ``max_norm`` and ``ensemble_size`` (every parameter has the member axis first), each
    member's gradient is clipped by its own norm, so members stay independent; the total
    norm over all members is returned.

    The norm is summed in float64: float32 squares overflow once a gradient passes about
    1e19, which pre-training meets while every gradient is still finite (an elementwise
    optimiser such as Adam takes such a step in its stride). So the norm is infinite or NaN
    only when a gradient is.
    """
    grads = [p.grad for p in parameters if p.grad is not None]
    if not grads:
        return torch.zeros((), dtype=torch.float64)
    if max_norm is None or ensemble_size is None:
        total = total_norm(grads)
        if max_norm is not None:
            torch.nn.utils.clip_grads_with_norm_(parameters, max_norm, total)
        return total
    per_member = torch.linalg.vector_norm(torch.stack(member_norms(grads, ensemble_size)), dim=0)
    scale = (max_norm / (per_member + 1e-6)).clamp(max=1.0)  # clip_grad_norm_'s rule, per member
    for g in grads:
        g.mul_(scale.to(g.dtype).reshape(-1, *([1] * (g.dim() - 1))))
    return torch.linalg.vector_norm(per_member)


def total_norm(grads: list[torch.Tensor]) -> torch.Tensor:
    """The norm of all the gradients together (each tensor's norm summed in float64, in one
    multi-tensor call).

    >>> total_norm([torch.tensor([3.0]), torch.tensor([4.0])]).item()
    5.0
    """
    return torch.linalg.vector_norm(torch.stack(torch._foreach_norm(grads, 2, dtype=torch.float64)))


def member_norms(grads: list[torch.Tensor], members: int) -> list[torch.Tensor]:
    """Each gradient's norm per member (float64, shape ``(E,)``); the member axis comes first."""
    for g in grads:
        if g.dim() == 0 or g.shape[0] != members:
            raise ValueError(
                f"per-member clipping needs the member axis first ({members} members), "
                f"got a gradient of shape {tuple(g.shape)}"
            )
    return [torch.linalg.vector_norm(g.reshape(members, -1), dim=1, dtype=torch.float64) for g in grads]
