"""Argument checks shared across the library."""

from __future__ import annotations

from collections.abc import Sequence

import torch

__all__ = ["check_integer", "check_output", "require_method"]


def check_integer(name: str, value: object, minimum: int) -> int:
    """``value`` if it is an ``int`` (not a ``bool``) of at least ``minimum``, else a ``ValueError``.

    >>> check_integer("window_length", 10, 1)
    10
    >>> check_integer("window_length", True, 1)
    Traceback (most recent call last):
    ...
    ValueError: window_length must be an integer >= 1, got True
    """
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return value


def check_output(value: object, expected: Sequence[int], model: object, call: str) -> torch.Tensor:
    """``value`` if it is a tensor of shape ``expected``, else a ``ValueError`` naming the model.

    A model's output is checked where the filter receives it, so a wrong shape (``(B, N, 1)``
    for ``(B, N)``, say) is reported with the model, its method and the shape expected instead
    of as a broadcasting error further on.

    Args:
        value: what the model returned.
        expected: the shape it should have.
        model: the model (its class names it in the error).
        call: the method and its arguments, as the error shows them (``"log_prob(y, x)"``).

    >>> check_output(torch.zeros(2, 3), (2, 3), object(), "log_prob(y, x)").shape
    torch.Size([2, 3])
    >>> check_output(torch.zeros(2, 3, 1), (2, 3), object(), "log_prob(y, x)")
    Traceback (most recent call last):
    ...
    ValueError: object.log_prob(y, x): expected shape (2, 3) (B, N), got (2, 3, 1)
    """
    if not isinstance(value, torch.Tensor) or value.shape != expected:
        expected = tuple(expected)
        got = tuple(value.shape) if isinstance(value, torch.Tensor) else type(value).__name__
        names = {2: " (B, N)", 3: " (B, N, d)"}.get(len(expected), "")
        raise ValueError(f"{type(model).__name__}.{call}: expected shape {expected}{names}, got {got}")
    return value


def require_method(model: object, method: str, role: str, why: str) -> None:
    """A ``TypeError`` naming ``model`` (as ``role``) unless it has a callable ``method``.

    Args:
        model: the model to check.
        method: the method it needs.
        role: what the model is in the filter (``"dynamics"``).
        why: what needs the method, for the message.

    >>> require_method(object(), "log_prob", "dynamics", "the marginal resampling gradient")
    Traceback (most recent call last):
    ...
    TypeError: dynamics object has no log_prob method, which the marginal resampling gradient needs
    """
    if not callable(getattr(model, method, None)):
        raise TypeError(f"{role} {type(model).__name__} has no {method} method, which {why} needs")
