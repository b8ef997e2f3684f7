"""Rolling windows over an observation stream, from a simulator or a recording.

A *stream* is a TensorDict of batch ``[B, T]`` holding ``"observation"``
``(B, T, d_y)`` and, when ground truth exists, ``"state"`` ``(B, T, d_x)``.
:class:`RollingWindows` yields its contiguous ``[B, L]`` windows in order; the
last one is shorter when ``L`` does not divide ``T`` (it is kept, not dropped).
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from oldpf_td.checks import check_integer
from oldpf_td.data.labels import labelled_rows

__all__ = ["RollingWindows", "as_stream", "load_stream", "save_stream"]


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


def _read_csv(path: Path) -> dict[str, np.ndarray]:
    """Rows of numbers; an empty cell or ``nan`` is a missing value, anything else an error."""
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a text file; a .csv stream has one row of numbers a step") from None
    rows: list[list[float]] = []
    for number, line in enumerate(text.splitlines(), start=1):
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
    return {"observation": np.asarray(rows, dtype=np.float64)}


def _read_npy(path: Path) -> dict[str, np.ndarray]:
    """A plain numeric array; never unpickled."""
    with path.open("rb") as handle:
        magic = handle.read(len(_NPY_MAGIC))
    if magic.startswith(b"PK"):  # a zip: an .npz archive under an .npy name
        raise ValueError(f"{path}: a .npz archive, not one .npy array; save observations with numpy.save")
    if magic != _NPY_MAGIC:
        raise ValueError(f"{path}: not a .npy file (no numpy header); save observations with numpy.save")
    try:
        array = np.load(path, allow_pickle=False)
    except (ValueError, EOFError) as err:  # numpy's own message names no file
        if "pickle" in str(err):
            raise ValueError(f"{path}: an array of Python objects, not numbers (not unpickled)") from None
        raise ValueError(f"{path}: unreadable .npy array ({err})") from err
    return {"observation": array}


def _read_pt(path: Path) -> dict:
    """The dict of tensors :func:`save_stream` writes."""
    try:
        content = torch.load(path, weights_only=True)
    except Exception as err:  # not a plain dict of tensors, or a corrupted file
        raise ValueError(
            f"{path}: cannot read it as a dict of tensors ({type(err).__name__}); "
            "save streams with oldpf_td.data.windows.save_stream"
        ) from err
    if not isinstance(content, dict) or "observation" not in content:
        raise ValueError(f"{path}: expected a dict with key 'observation'")
    return content


_NPY_MAGIC = b"\x93NUMPY"
_READERS = {".pt": _read_pt, ".npy": _read_npy, ".csv": _read_csv}


def _numbers(path: Path | str, key: str, value: object, dtype: torch.dtype) -> torch.Tensor:
    """``value`` as a real tensor of ``dtype``, or a ``ValueError`` naming the file (or the
    function) and key."""
    if isinstance(value, np.ndarray) and value.dtype.kind not in "biuf":
        raise ValueError(f"{path}: {key!r} is an array of dtype {value.dtype}, expected real numbers")
    try:
        tensor = torch.as_tensor(value)
    except (TypeError, ValueError, RuntimeError) as err:
        raise ValueError(f"{path}: {key!r} is not an array of numbers (a {type(value).__name__})") from err
    if tensor.is_complex():
        raise ValueError(f"{path}: {key!r} holds complex values, expected real numbers")
    return tensor.to(dtype)


def as_stream(
    observations: object,
    states: object | None = None,
    *,
    dtype: torch.dtype | None = None,
    like: torch.nn.Module | None = None,
    device: torch.device | str | None = None,
    copies: int = 1,
) -> TensorDict:
    """A stream TensorDict of batch ``[B, T]`` from arrays, lists or tensors, in the model's dtype.

    The filter takes observations of its parameters' dtype and device and refuses others
    (a float64 numpy array against a float32 model, say); this converts them. A 1-d series
    ``(T,)`` is one stream of scalar observations, a 2-d array ``(T, d_y)`` one stream, a
    3-d one ``(B, T, d_y)`` ``B`` streams. NaN rows stay missing measurements (a ``state``
    may label only some steps the same way); integers become floating point. The stream holds
    copies: changing the input afterwards leaves it as it was.

    Args:
        observations: the observations, a numpy array, a (nested) list or a tensor.
        states: the true states, laid out as ``observations`` (``(T,)``, ``(T, d_x)`` or
            ``(B, T, d_x)``), or ``None``.
        dtype: the floating dtype of the stream. ``None``: that of ``like``'s first floating
            parameter or buffer; without ``like``, torch's default dtype (``float32`` unless
            changed), not the input's (numpy's ``float64``).
        like: a filter or model whose dtype (unless ``dtype`` is given) and device (unless
            ``device`` is given) the stream takes.
        device: the stream's device (``None``: ``like``'s, else the CPU).
        copies: the given streams repeated ``copies`` times as rows: ``B copies`` streams, row
            ``k B + b`` a copy of stream ``b``. The filter gives each row its own cloud and its
            own draws, so ``C`` copies of one series are ``C`` independent particle runs over it
            in one call (a log-likelihood's Monte Carlo spread, or ``C`` gradients averaged at
            each online step).

    Raises:
        ValueError: values that are not real numbers, a shape that is not ``(T,)``,
            ``(T, d)`` or ``(B, T, d)``, states whose ``(B, T)`` differ from the observations',
            an infinite value, a finite one that overflows ``dtype``, a partly NaN row, or
            ``copies < 1``.

    >>> import numpy as np
    >>> stream = as_stream(np.linspace(0.0, 1.0, 5), states=np.zeros(5))
    >>> stream.batch_size, stream["observation"].shape, stream["observation"].dtype
    (torch.Size([1, 5]), torch.Size([1, 5, 1]), torch.float32)
    >>> as_stream([[0.5, 1.0], [1.5, 2.0]], dtype=torch.float64)["observation"].dtype
    torch.float64
    >>> as_stream(np.linspace(0.0, 1.0, 5), copies=4).batch_size  # four runs over one series
    torch.Size([4, 5])
    """
    check_integer("as_stream: copies", copies, 1)
    reference = _floating_reference(like)
    if dtype is None:
        dtype = torch.get_default_dtype() if reference is None else reference.dtype
    if not dtype.is_floating_point:
        raise ValueError(f"as_stream: dtype must be a floating dtype, got {dtype}")
    if device is None and reference is not None:
        device = reference.device
    entries = {"observation": _stream_entry("observation", observations, dtype)}
    if states is not None:
        entries["state"] = _stream_entry("state", states, dtype)
    batch = entries["observation"].shape[:2]
    for key, tensor in entries.items():
        if tensor.shape[:2] != batch:
            given, expected = tuple(tensor.shape[:2]), tuple(batch)
            raise ValueError(f"as_stream: {key!r} has (B, T) {given}, the observations {expected}")
        labelled_rows(tensor, key=f"as_stream: {key!r}")  # NaN rows or finite rows only
    if copies > 1:
        entries = {key: tensor.repeat(copies, 1, 1) for key, tensor in entries.items()}
        batch = (batch[0] * copies, batch[1])
    return TensorDict(entries, batch_size=batch, device=device)


def _floating_reference(like: torch.nn.Module | None) -> torch.Tensor | None:
    """``like``'s first floating parameter or buffer (``None``: none, or no ``like``)."""
    if like is None:
        return None
    if not isinstance(like, torch.nn.Module):
        raise ValueError(f"as_stream: like must be a torch.nn.Module, got a {type(like).__name__}")
    tensors = (*like.parameters(), *like.buffers())
    return next((t for t in tensors if t.is_floating_point()), None)


def _stream_entry(key: str, value: object, dtype: torch.dtype) -> torch.Tensor:
    """One entry of :func:`as_stream`: converted to ``dtype`` and laid out as ``(B, T, d)``."""
    if isinstance(value, np.ndarray):  # a copy: no alias of the caller's array, and no warning
        value = np.array(value)  # from torch on a read-only one (a pandas column's values)
    wide = _numbers("as_stream", key, value, torch.float64).clone()
    if wide.dim() not in (1, 2, 3):
        shape = tuple(wide.shape)
        raise ValueError(f"as_stream: {key!r} must have shape (T,), (T, d) or (B, T, d), got {shape}")
    tensor = wide.to(dtype)
    overflow = torch.isinf(tensor) & ~torch.isinf(wide)
    if bool(overflow.any()):
        value = wide[overflow][0].item()
        raise ValueError(f"as_stream: {key!r} holds {value:g}, which overflows {dtype}")
    if tensor.dim() == 1:
        return tensor.reshape(1, -1, 1)
    return tensor.unsqueeze(0) if tensor.dim() == 2 else tensor


def save_stream(stream: TensorDictBase, path: str | Path) -> None:
    """Save a stream TensorDict to ``path`` (a ``.pt`` file) for :func:`load_stream`.

    The file is written whole or not at all (a temporary file, then a rename), so a process
    following a growing recording (``examples/follow_growing_file.py``) never reads half of one.

    Args:
        stream: a stream TensorDict of batch ``[B, T]``.
        path: the file to write, with the suffix ``.pt``.

    >>> import tempfile, os
    >>> path = os.path.join(tempfile.mkdtemp(), "stream.pt")
    >>> save_stream(TensorDict({"observation": torch.zeros(1, 4, 2)}, [1, 4]), path)
    >>> load_stream(path).batch_size
    torch.Size([1, 4])
    """
    path = Path(path)
    if path.suffix.lower() != ".pt":
        raise ValueError(f"{path}: save_stream writes .pt files, got suffix {path.suffix!r}")
    tmp = path.with_name(path.name + ".tmp")
    torch.save(stream.to_dict(), tmp)
    os.replace(tmp, path)


def load_stream(
    path: str | Path,
    *,
    state_dim: int | None = None,
    obs_dim: int | None = None,
    dtype: torch.dtype = torch.float32,
) -> TensorDict:
    """Load a recorded stream as a TensorDict of batch ``[B, T]``.

    Accepted files:

    - ``.pt``: a dict (or TensorDict) saved by :func:`save_stream`, with
      ``observation`` ``(B, T, d_y)`` and optionally ``state``;
    - ``.npy``: a plain numeric array of observations, ``(T, d_y)`` or ``(B, T, d_y)``
      (never unpickled);
    - ``.csv``: one time step per row, one column per observation dimension
      (``#`` comments allowed). Empty cells or ``nan`` mark missing measurements.

    With ``state_dim``, the last ``state_dim`` columns of a ``.npy`` or ``.csv`` are the
    ``state``. A ``state`` may label only some steps: the others are NaN rows, as missing
    observations are (:mod:`oldpf_td.data.labels`); a partly NaN row is refused, naming it.
    Every error names the file.

    Args:
        path: the file.
        state_dim: ``.npy`` and ``.csv``: the trailing columns that are the state; ``.pt``:
            the expected ``d_x`` of its ``state`` (checked when given).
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
    if suffix not in _READERS:
        raise ValueError(f"{path}: unsupported file type {suffix!r}; use .pt, .npy or .csv")
    if not path.is_file():
        raise ValueError(f"{path}: not a file")
    try:
        content = _READERS[suffix](path)
    except OSError as err:  # permissions, a disk error
        raise OSError(f"{path}: cannot read it ({err.strerror or err})") from err
    entries = {k: _numbers(path, k, v, dtype) for k, v in content.items()}
    if state_dim is not None:
        entries = _split_state(path, entries, state_dim)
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
    if "state" in entries:
        labelled_rows(entries["state"], key=f"{path}: 'state'")  # NaN rows or finite rows only
    return TensorDict(entries, batch_size=batch)


def _split_state(path: Path, entries: dict[str, torch.Tensor], state_dim: int) -> dict[str, torch.Tensor]:
    """The trailing ``state_dim`` columns of a table as ``state`` (a ``.pt``'s own is checked)."""
    if "state" in entries:
        if entries["state"].shape[-1] != state_dim:
            raise ValueError(
                f"{path}: expected a 'state' of dimension {state_dim}, got {tuple(entries['state'].shape)}"
            )
        return entries
    table = entries["observation"]
    if table.shape[-1] <= state_dim:
        raise ValueError(
            f"{path}: {table.shape[-1]} columns cannot hold observations and {state_dim} state columns"
        )
    return {"observation": table[..., :-state_dim], "state": table[..., -state_dim:]}
