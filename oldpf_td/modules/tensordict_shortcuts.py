"""Fast paths around tensordict's generic validation for values the filter step computes itself.

They call private tensordict 0.14 methods (``_set_str``, ``_get_str``, ``_new_unsafe``) and fall
back to the public API wherever those do not apply: re-check this module on a tensordict upgrade.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase

__all__ = ["any_on_host", "host_reads_are_cheap", "new_particles", "set_computed"]

NestedKey = str | tuple[str, ...]


def set_computed(tensordict: TensorDictBase, key: NestedKey, value: torch.Tensor) -> None:
    """``tensordict.set(key, value)`` for a tensor computed from ``tensordict``'s own entries.

    Such a value has the batch shape and device of its inputs by construction,
    so on a plain ``TensorDict`` (and a plain nested one for a two-part key) the
    generic validation of ``set`` is skipped: it costs a few microseconds a
    call, a measurable share of a filter step at small sizes. Locking is still
    honoured. Anything else goes through ``set``.
    """
    if type(tensordict) is TensorDict:
        if type(key) is str:
            tensordict._set_str(key, value, inplace=False, validated=True)
            return
        if len(key) == 2:
            inner = tensordict._get_str(key[0], None)
            if type(inner) is TensorDict:
                inner._set_str(key[1], value, inplace=False, validated=True)
                return
    tensordict.set(key, value)


def new_particles(source: dict[str, torch.Tensor], like: torch.Tensor, device) -> TensorDict:
    """``TensorDict(source, batch_size=like.shape[:2], device=device)``, cheaply when it is safe.

    When every value lies on ``device`` (or ``device`` is ``None``) and has the
    leading shape of ``like``, the generic constructor's per-entry validation
    (device casts, shape checks) has nothing to do and is skipped.
    """
    batch_size = like.shape[:2]
    if all(
        type(value) is torch.Tensor
        and value.shape[:2] == batch_size
        and (device is None or value.device == device)
        for value in source.values()
    ):
        return TensorDict._new_unsafe(source, batch_size=batch_size, device=device)
    return TensorDict(source, batch_size=batch_size, device=device)


def host_reads_are_cheap(tensor: torch.Tensor) -> bool:
    """Whether a step may read a value of ``tensor`` on the host to skip work (``bool(t.any())``).

    On the CPU, eager, such a read costs about one small operation; on another device it waits
    for the queued work (a synchronisation), and a compiled graph would break there, so a step
    then does the work it could have skipped.

    >>> host_reads_are_cheap(torch.zeros(2))
    True
    """
    return not torch.compiler.is_compiling() and tensor.is_cpu


def any_on_host(mask: torch.Tensor) -> bool:
    """``bool(mask.any())``, read on the host; a one-element mask (one stream) is read as it is,
    without the reduction (an operation a step fewer at one stream).

    >>> any_on_host(torch.tensor([False, True])), any_on_host(torch.zeros(1, 1, dtype=torch.bool))
    (True, False)
    """
    if mask.numel() == 1:
        return bool(mask)
    return bool(mask.any())
