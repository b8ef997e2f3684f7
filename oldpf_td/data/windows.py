"""Rolling windows over an observation stream, from a simulator or a recording.

A *stream* is a TensorDict of batch ``[B, T]`` holding ``"observation"``
``(B, T, d_y)`` and, when ground truth exists, ``"state"`` ``(B, T, d_x)``.
:class:`RollingWindows` yields its contiguous ``[B, L]`` windows in order; the
last one is shorter when ``L`` does not divide ``T`` (it is kept, not dropped).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from oldpf_td.checks import check_integer

__all__ = ["RollingWindows", "load_stream", "save_stream"]


class RollingWindows:
    """Iterate over contiguous windows of length ``L`` of a stream.

    Args:
        stream: TensorDict of batch ``[B, T]``.
        window_length: ``L >= 1``.
        start_window: index of the first window to yield (resuming).

    >>> stream = TensorDict({"observation": torch.zeros(2, 25, 1)}, [2, 25])
    >>> [w.batch_size[1] for w in RollingWindows(stream, 10)]
    [10, 10, 5]
    """

    def __init__(self, stream: TensorDictBase, window_length: int, start_window: int = 0) -> None:
        if not isinstance(stream, TensorDictBase) or stream.batch_dims != 2:
            raise ValueError("stream: expected a TensorDict with batch size [B, T]")
        check_integer("window_length", window_length, 1)
        check_integer("start_window", start_window, 0)
        length = stream.batch_size[1]
        if length < 1:
            raise ValueError("stream: it holds no time steps")
        self.stream = stream
        self.window_length = window_length
        self.start_window = start_window

    def __len__(self) -> int:
        return math.ceil(self.stream.batch_size[1] / self.window_length) - self.start_window

    def __iter__(self) -> Iterator[TensorDictBase]:
        total = self.stream.batch_size[1]
        for start in range(self.start_window * self.window_length, total, self.window_length):
            yield self.stream[:, start : start + self.window_length]


def _read_csv(path: Path) -> np.ndarray:
    """Rows of numbers; an empty cell or ``nan`` is a missing value, anything else an error."""
    rows: list[list[float]] = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        row = []
        for cell in line.split(","):
            cell = cell.strip()
            try:
                row.append(float(cell) if cell else float("nan"))
            except ValueError:
                raise ValueError(f"{path}, line {number}: {cell!r} is not a number") from None
        if rows and len(row) != len(rows[0]):
            raise ValueError(f"{path}, line {number}: {len(row)} columns, expected {len(rows[0])}")
        rows.append(row)
    if not rows:
        raise ValueError(f"{path}: no observations")
    return np.asarray(rows, dtype=np.float64)


def save_stream(stream: TensorDictBase, path: str | Path) -> None:
    """Save a stream TensorDict to ``path`` (a ``.pt`` file) for :func:`load_stream`."""
    torch.save(stream.to_dict(), Path(path))


def load_stream(
    path: str | Path, obs_dim: int | None = None, dtype: torch.dtype = torch.float32
) -> TensorDict:
    """Load a recorded stream as a TensorDict of batch ``[B, T]``.

    Accepted files:

    - ``.pt``: a dict (or TensorDict) saved by :func:`save_stream`, with
      ``observation`` ``(B, T, d_y)`` and optionally ``state``;
    - ``.npy``: a plain array of observations, ``(T, d_y)`` or ``(B, T, d_y)``;
    - ``.csv``: one time step per row, one column per observation dimension
      (``#`` comments allowed). Empty cells or ``nan`` mark missing measurements.

    Args:
        path: the file.
        obs_dim: the expected ``d_y`` (checked when given).
        dtype: floating dtype of the returned tensors.

    >>> import tempfile, os
    >>> folder = tempfile.mkdtemp()
    >>> np.save(os.path.join(folder, "obs.npy"), np.zeros((7, 2)))
    >>> load_stream(os.path.join(folder, "obs.npy"), obs_dim=2).batch_size
    torch.Size([1, 7])
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no recorded stream at {path}")
    suffix = path.suffix.lower()
    if suffix == ".pt":
        try:
            content = torch.load(path, weights_only=True)
        except Exception as err:  # not a plain dict of tensors, or a corrupted file
            raise ValueError(
                f"{path}: cannot read it as a dict of tensors ({type(err).__name__}); "
                "save streams with oldpf_td.data.windows.save_stream"
            ) from err
        if not isinstance(content, dict) or "observation" not in content:
            raise ValueError(f"{path}: expected a dict with key 'observation'")
        entries = {k: torch.as_tensor(v).to(dtype) for k, v in content.items()}
    elif suffix == ".npy":
        entries = {"observation": torch.as_tensor(np.load(path)).to(dtype)}
    elif suffix == ".csv":
        entries = {"observation": torch.as_tensor(_read_csv(path)).to(dtype)}
    else:
        raise ValueError(f"{path}: unsupported file type {suffix!r}; use .pt, .npy or .csv")
    observation = entries["observation"]
    if observation.dim() == 2:
        entries = {k: v.unsqueeze(0) for k, v in entries.items()}
        observation = entries["observation"]
    if observation.dim() != 3:
        raise ValueError(
            f"{path}: 'observation' must have shape (T, d_y) or (B, T, d_y), got {tuple(observation.shape)}"
        )
    if obs_dim is not None and observation.shape[-1] != obs_dim:
        raise ValueError(
            f"{path}: expected observations of dimension {obs_dim}, got shape {tuple(observation.shape)}"
        )
    batch = observation.shape[:2]
    for key, value in entries.items():
        if value.shape[:2] != batch:
            raise ValueError(
                f"{path}: {key!r} of shape {tuple(value.shape)} does not match batch {tuple(batch)}"
            )
    return TensorDict(entries, batch_size=batch)
