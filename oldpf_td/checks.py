"""Argument checks shared across the library."""

from __future__ import annotations

__all__ = ["check_integer"]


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
