"""Causal, per-stream re-normalisation of observations during online filtering.

A filter pre-trained on one distribution of observations sees its inputs in the
pre-training statistics' units (its networks act on standardised observations).
When the online observations come at another scale (the `paper` linear Gaussian
variant: ``y = 10 x`` online against ``y = 0.5 x`` in pre-training, twenty
times larger), every network input is saturated and no learning rate moves a
gain that far in a few hundred optimiser steps. :class:`RunningObservationNorm`
is the unsupervised remedy known from test-time adaptation (and TorchRL's
``VecNorm``): it maps each stream's observations onto the pre-training mean and
standard deviation, using only that stream's observations seen so far.

It is causal at the window level: window ``k`` is mapped with the statistics
of windows ``0 .. k-1`` (window 0 is left as it is), so no estimate depends on
a future observation. Missing observations (NaN rows) are skipped by the
statistics and stay missing. The map is per dimension and affine, so it suits
observations whose scale shifts (a gain, a unit); it assumes the shift lies in
the observation, not in the state, and it does not suit angles.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase

__all__ = ["RunningObservationNorm"]


class RunningObservationNorm:
    """Map each stream's observations onto reference statistics, from the past only.

    ``y -> ref_mean + ref_std * (y - mean_past) / std_past`` per stream and per
    dimension of ``dims``, where ``mean_past`` and ``std_past`` are the stream's
    running mean and standard deviation (float64, merged window by window) over
    the observations of the windows already :meth:`update`-d. Until a dimension
    has ``min_count`` observations of a stream, that stream's dimension is left
    as it is.

    Args:
        reference_mean: ``(d_y,)`` the pre-training mean.
        reference_std: ``(d_y,)`` the pre-training standard deviation (positive).
        dims: the dimensions to map (default: all).
        key: the observation key of the windows.
        min_count: observations needed before a dimension is mapped (``>= 2``).

    >>> from tensordict import TensorDict
    >>> norm = RunningObservationNorm(torch.zeros(1), torch.ones(1))
    >>> first = TensorDict({"observation": torch.tensor([[[10.0], [30.0]]])}, [1, 2])
    >>> norm(first)["observation"].flatten().tolist()     # nothing seen yet: unchanged
    [10.0, 30.0]
    >>> norm.update(first)
    >>> later = TensorDict({"observation": torch.tensor([[[20.0], [40.0]]])}, [1, 2])
    >>> [round(v, 3) for v in norm(later)["observation"].flatten().tolist()]  # mean 20, std 14.14
    [0.0, 1.414]
    """

    def __init__(
        self,
        reference_mean: torch.Tensor,
        reference_std: torch.Tensor,
        dims: Sequence[int] | None = None,
        key: str = "observation",
        min_count: int = 2,
    ) -> None:
        if reference_mean.dim() != 1 or reference_mean.shape != reference_std.shape:
            raise ValueError(
                f"reference_mean {tuple(reference_mean.shape)} and reference_std "
                f"{tuple(reference_std.shape)}: expected two vectors of shape (d_y,)"
            )
        if not bool((reference_std > 0).all()):
            raise ValueError(f"reference_std must be positive, got {reference_std.tolist()}")
        if min_count < 2:
            raise ValueError(
                f"min_count must be >= 2 (a standard deviation needs two values), got {min_count}"
            )
        width = reference_mean.shape[0]
        chosen = list(range(width)) if dims is None else list(dims)
        if not chosen or any(not 0 <= d < width for d in chosen) or len(set(chosen)) != len(chosen):
            raise ValueError(f"dims must be distinct indices in [0, {width}), got {chosen}")
        self.reference_mean = reference_mean.detach().to(torch.float64)
        self.reference_std = reference_std.detach().to(torch.float64)
        self.mapped = torch.zeros(width, dtype=torch.bool)
        self.mapped[chosen] = True
        self.key = key
        self.min_count = min_count
        self.count: torch.Tensor | None = None  # (B, d_y) observations seen per stream
        self.mean: torch.Tensor | None = None
        self.m2: torch.Tensor | None = None  # sum of squared deviations from the mean

    def _observations(self, window: TensorDictBase) -> torch.Tensor:
        if self.key not in window.keys():
            raise KeyError(f"window has no key {self.key!r}; keys: {sorted(map(str, window.keys()))}")
        y = window.get(self.key)
        width = self.reference_mean.shape[0]
        if y.dim() != 3 or y.shape[-1] != width:
            raise ValueError(f"{self.key!r}: expected shape (B, L, {width}), got {tuple(y.shape)}")
        if self.count is not None and y.shape[0] != self.count.shape[0]:
            raise ValueError(
                f"{self.key!r}: expected {self.count.shape[0]} streams (as before), got {y.shape[0]}"
            )
        return y

    def update(self, window: TensorDictBase) -> None:
        """Add the window's observations (NaN skipped) to each stream's statistics."""
        y = self._observations(window).detach().to(torch.float64)
        present = ~torch.isnan(y)
        values = torch.where(present, y, torch.zeros_like(y))
        n = present.sum(1).to(torch.float64)
        mean = values.sum(1) / n.clamp_min(1)
        m2 = (torch.where(present, y - mean.unsqueeze(1), torch.zeros_like(y)) ** 2).sum(1)
        if self.count is None:
            self.count, self.mean, self.m2 = n, mean, m2
            return
        assert self.mean is not None and self.m2 is not None
        total = self.count + n
        delta = mean - self.mean
        share = torch.where(total > 0, n / total.clamp_min(1), torch.zeros_like(total))
        self.m2 = self.m2 + m2 + delta**2 * self.count * share
        self.mean = self.mean + delta * share
        self.count = total

    def __call__(self, window: TensorDictBase) -> TensorDictBase:
        """The window with its observations mapped (a new TensorDict; the input is kept)."""
        y = self._observations(window)
        if self.count is None:
            return window
        assert self.mean is not None
        std = self._std()
        ready = (self.count >= self.min_count) & self.mapped.to(y.device) & (std > 0)
        scale = torch.where(ready, self.reference_std.to(y.device) / std.where(ready, 1.0), 1.0)
        shift = torch.where(ready, self.reference_mean.to(y.device) - self.mean * scale, 0.0)
        mapped = (y.to(torch.float64) * scale.unsqueeze(1) + shift.unsqueeze(1)).to(y.dtype)
        out = window.copy()
        out.set(self.key, mapped)
        return out

    def statistics(self) -> dict[str, torch.Tensor]:
        """Each stream's count, mean and (unbiased) standard deviation so far, ``(B, d_y)``."""
        if self.count is None:
            raise RuntimeError("no window has been added yet (call update first)")
        assert self.mean is not None
        return {"count": self.count, "mean": self.mean, "std": self._std()}

    def _std(self) -> torch.Tensor:
        """The unbiased standard deviation of what each stream has seen (0 below two values)."""
        assert self.count is not None and self.m2 is not None
        return (self.m2 / (self.count - 1).clamp_min(1)).sqrt()

    def state_dict(self) -> dict[str, torch.Tensor | None]:
        """The running statistics (for checkpoints)."""
        return {"count": self.count, "mean": self.mean, "m2": self.m2}

    def load_state_dict(self, state: dict[str, torch.Tensor | None]) -> None:
        """Restore the running statistics of :meth:`state_dict`."""
        self.count, self.mean, self.m2 = state["count"], state["mean"], state["m2"]
