"""Lazy re-exports for the packages' ``__init__`` (PEP 562): a name is imported on first use.

The packages list their public names once, in a mapping of name to defining module; importing
``oldpf_td`` stays cheap and free of import cycles, and ``dir()`` and ``__all__`` list them all.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from typing import Any


def lazy_exports(
    package: str, exports: Mapping[str, str]
) -> tuple[Callable[[str], Any], Callable[[], list[str]], list[str]]:
    """``(__getattr__, __dir__, __all__)`` for a package re-exporting ``exports``.

    >>> getattr_, dir_, all_ = lazy_exports("demo", {"sqrt": "math"})
    >>> getattr_("sqrt")(9.0), all_
    (3.0, ['sqrt'])
    >>> getattr_("cbrt")
    Traceback (most recent call last):
        ...
    AttributeError: module 'demo' has no attribute 'cbrt'
    """

    def get_attribute(name: str) -> Any:
        module = exports.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        return getattr(importlib.import_module(module), name)

    names = sorted(exports)

    def list_names() -> list[str]:
        return names

    return get_attribute, list_names, names
