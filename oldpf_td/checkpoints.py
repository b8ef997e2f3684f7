"""Checksummed checkpoint files, and the set-up a resume is compared on.

A checkpoint file is three parts:

1. the line ``oldpf_td checkpoint`` (:data:`MAGIC`);
2. a JSON header line: ``{"format_version": 1, "sha256": ..., "payload_bytes": ...}``;
3. the payload, the ``torch.save`` bytes of the state (``payload_bytes`` of them).

:func:`read_checkpoint` refuses, with a :class:`CheckpointError` naming the file and what
failed, a file without the header, of another format version, shorter than its header says,
or whose payload's sha256 is not the one recorded (a flipped bit anywhere in it).
:func:`write_checkpoint` writes a temporary file, syncs it and renames it over the old one,
so a crash leaves the previous checkpoint whole.

What a resume depends on is stored as a flat dict of plain values (a *set-up*);
:func:`setup_differences` lists every value that differs between the saved and the given
set-up, ``"name: saved X, given Y"``, so a refusal names all of them at once.
:class:`StreamFingerprint` is the sha256 of the observations consumed, window by window.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

__all__ = [
    "FORMAT_VERSION",
    "MAGIC",
    "CheckpointError",
    "SetupMismatchError",
    "StreamFingerprint",
    "module_structure",
    "read_checkpoint",
    "setup_differences",
    "write_checkpoint",
]

#: The first line of every checkpoint file.
MAGIC = b"oldpf_td checkpoint\n"
#: The checkpoint layout this library writes and reads.
FORMAT_VERSION = 1
#: How many differing tensors of a structure a refusal lists.
_LISTED = 6


class CheckpointError(RuntimeError):
    """A checkpoint file that cannot be trusted: unreadable, corrupted or of another format."""


class SetupMismatchError(ValueError):
    """A checkpoint of another set-up; the message lists each differing value."""


def write_checkpoint(path: str | Path, state: Mapping[str, Any]) -> None:
    """Write ``state`` to ``path`` with its checksum, atomically.

    >>> import tempfile
    >>> path = Path(tempfile.mkdtemp()) / "run.pt"
    >>> write_checkpoint(path, {"windows_done": 3, "x": torch.ones(2)})
    >>> read_checkpoint(path)["windows_done"]
    3
    """
    path = Path(path)
    buffer = io.BytesIO()
    torch.save(dict(state), buffer)
    payload = buffer.getvalue()
    header = {
        "format_version": FORMAT_VERSION,
        "sha256": hashlib.sha256(payload).hexdigest(),
        "payload_bytes": len(payload),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    _write_file(tmp, [MAGIC, json.dumps(header).encode() + b"\n", payload])
    os.replace(tmp, path)


def _write_file(path: Path, parts: list[bytes]) -> None:
    """Write ``parts`` to ``path`` and sync it to disk before it is renamed into place."""
    with path.open("wb") as handle:
        for part in parts:
            handle.write(part)
        handle.flush()
        os.fsync(handle.fileno())


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """The state :func:`write_checkpoint` wrote, once its format and checksum are verified.

    Raises:
        CheckpointError: naming the file and what failed (no header, format version,
            truncated payload, checksum, unpicklable payload).
    """
    path = Path(path)
    data = path.read_bytes()
    if not data.startswith(MAGIC):
        raise CheckpointError(
            f"checkpoint {path} is unreadable: it does not start with the oldpf_td checkpoint header "
            f"(format version {FORMAT_VERSION}); a file written before checksummed checkpoints, or not "
            "a checkpoint: start afresh (resume=false) or remove it"
        )
    end = data.find(b"\n", len(MAGIC))
    header = _header(path, data[len(MAGIC) : end] if end >= 0 else b"")
    version = header.get("format_version")
    if version != FORMAT_VERSION:
        raise CheckpointError(
            f"checkpoint {path} has format version {version!r}; this oldpf_td reads format version "
            f"{FORMAT_VERSION}: resume it with the oldpf_td that wrote it, or start afresh"
        )
    payload = data[end + 1 :]
    expected = header.get("payload_bytes")
    if len(payload) != expected:
        raise CheckpointError(
            f"checkpoint {path} is unreadable: truncated or extended, {len(payload)} payload bytes where "
            f"its header records {expected}"
        )
    digest = hashlib.sha256(payload).hexdigest()
    if digest != header.get("sha256"):
        raise CheckpointError(
            f"checkpoint {path} is corrupted: checksum mismatch, the payload's sha256 is {digest[:16]}... "
            f"where its header records {str(header.get('sha256'))[:16]}...; not resuming from it"
        )
    try:
        return torch.load(io.BytesIO(payload), weights_only=True)
    except Exception as err:  # a payload this library wrote always loads
        message = f"checkpoint {path} is unreadable: its verified payload does not load ({err})"
        raise CheckpointError(message) from err


def _header(path: Path, line: bytes) -> dict[str, Any]:
    try:
        header = json.loads(line)
    except ValueError:
        header = None
    if not isinstance(header, dict):
        raise CheckpointError(f"checkpoint {path} is unreadable: its header line is not a JSON object")
    return header


class StreamFingerprint:
    """The sha256 of a stream's observations, fed window by window.

    The same windows of the same observations (values, dtype and layout) give the same
    digest; anything else, another.

    >>> a, b = StreamFingerprint(), StreamFingerprint()
    >>> a.update(torch.zeros(1, 3, 2)); b.update(torch.zeros(1, 3, 2))
    >>> a.hexdigest() == b.hexdigest()
    True
    >>> b.update(torch.ones(1, 1, 2)); a.hexdigest() == b.hexdigest()
    False
    """

    def __init__(self) -> None:
        self._hash = hashlib.sha256()

    def update(self, observation: torch.Tensor) -> None:
        """Add one window's observations ``(B, L, d_y)``."""
        flat = observation.detach().to("cpu").contiguous().reshape(-1)
        self._hash.update(flat.view(torch.uint8).numpy().tobytes())

    def hexdigest(self) -> str:
        return self._hash.hexdigest()


def module_structure(module: nn.Module) -> dict[str, str]:
    """Each state-dict entry's shape and dtype: what a checkpoint's model must match.

    >>> module_structure(nn.Linear(3, 2))
    {'weight': '(2, 3) float32', 'bias': '(2,) float32'}
    """
    return {
        name: f"{tuple(value.shape)} {str(value.dtype).removeprefix('torch.')}"
        for name, value in module.state_dict().items()
    }


def setup_differences(saved: Mapping[str, Any], given: Mapping[str, Any]) -> list[str]:
    """One line per set-up value that differs, ``"name: saved X, given Y"``.

    A value that is itself a mapping (a structure) is compared entry by entry; a name on one
    side only (a plug-in's entry, :class:`~oldpf_td.online.OnlineLearner`) differs too, and its
    missing side reads ``<absent>``.

    >>> setup_differences({"window_length": 10, "streams": 2}, {"window_length": 20, "streams": 2})
    ['window_length: saved 10, given 20']
    >>> setup_differences({"streams": 2}, {"streams": 2, "anchor_rate": 0.1})
    ['anchor_rate: saved <absent>, given 0.1']
    """
    lines = []
    for name in dict.fromkeys([*saved, *given]):
        old, new = saved.get(name, _ABSENT), given.get(name, _ABSENT)
        if old == new:
            continue
        if isinstance(old, Mapping) and isinstance(new, Mapping):
            lines.append(_structure_difference(name, old, new))
        else:
            lines.append(f"{name}: saved {old!r}, given {new!r}")
    return lines


class _Absent:
    def __repr__(self) -> str:
        return "<absent>"

    __str__ = __repr__


_ABSENT = _Absent()


def _structure_difference(name: str, saved: Mapping[str, Any], given: Mapping[str, Any]) -> str:
    entries = [
        f"{key!r} saved {saved.get(key, _ABSENT)}, given {given.get(key, _ABSENT)}"
        for key in dict.fromkeys([*saved, *given])
        if saved.get(key, _ABSENT) != given.get(key, _ABSENT)
    ]
    more = f"; and {len(entries) - _LISTED} more" if len(entries) > _LISTED else ""
    return (
        f"{name}: saved {len(saved)} entries, given {len(given)}, {len(entries)} differ: "
        + "; ".join(entries[:_LISTED])
        + more
    )
