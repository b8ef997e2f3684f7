"""Sparse labels in a stream: which steps carry the true state, and the masks that choose them.

A stream's ``state`` (or ``label``) key may be known on some steps and NaN on the others, as
missing observations are: a row is either entirely finite (labelled) or entirely NaN
(unlabelled). A row that is only partly NaN is refused, naming its index, unless an explicit
per-coordinate mask says which coordinates are labelled.

Masks for studies and simulations: :func:`label_mask` labels every ``k``-th step, a random
fraction ``p`` of the steps, or bursts of ``length`` steps every ``period``; :func:`with_labels`
writes the chosen labels under their own key, keeping the full truth for evaluation.

>>> mask = label_mask(2, 10, every=5)
>>> mask.sum(-1).tolist()
[2, 2]
>>> state = torch.arange(6.0).reshape(1, 3, 2)
>>> state[0, 1] = float("nan")
>>> labelled_rows(state).tolist()
[[True, False, True]]
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

__all__ = ["LABEL_KEY", "label_mask", "labelled_rows", "with_labels"]

#: The key under which :func:`with_labels` writes the labels the learner may read.
LABEL_KEY = "label"


def labelled_rows(
    label: torch.Tensor, coordinate_mask: torch.Tensor | None = None, key: str = "state"
) -> torch.Tensor:
    """The ``(B, T)`` mask of labelled steps of ``label`` ``(B, T, d)``.

    Args:
        label: the labels, NaN rows where a step is unlabelled.
        coordinate_mask: ``(B, T, d)`` booleans, true where a coordinate is labelled; with it,
            a row may be partly labelled (the row counts as labelled where any coordinate is)
            and only the masked coordinates must be finite.
        key: the key's name, for error messages.

    Raises:
        ValueError: a row partly NaN without ``coordinate_mask`` (its index named), an inf, or a
            NaN under the mask.

    >>> labelled_rows(torch.tensor([[[1.0, float("nan")]]]))  # doctest: +ELLIPSIS
    Traceback (most recent call last):
        ...
    ValueError: 'state': row (b, t) = (0, 0) is partly NaN; give a per-coordinate mask ...
    """
    if torch.isinf(label).any():
        where = tuple(torch.isinf(label).any(-1).nonzero()[0].tolist())
        raise ValueError(f"{key!r}: an inf at row (b, t) = {where}; a label is finite or NaN")
    nan = torch.isnan(label)
    if coordinate_mask is None:
        partial = nan.any(-1) & ~nan.all(-1)
        if partial.any():
            where = tuple(partial.nonzero()[0].tolist())
            raise ValueError(
                f"{key!r}: row (b, t) = {where} is partly NaN; give a per-coordinate mask to label "
                "only some coordinates"
            )
        return ~nan.any(-1)
    if coordinate_mask.shape != label.shape or coordinate_mask.dtype != torch.bool:
        raise ValueError(
            f"coordinate_mask: expected booleans of shape {tuple(label.shape)}, got "
            f"{coordinate_mask.dtype} {tuple(coordinate_mask.shape)}"
        )
    if (nan & coordinate_mask).any():
        where = tuple((nan & coordinate_mask).any(-1).nonzero()[0].tolist())
        raise ValueError(f"{key!r}: row (b, t) = {where} is NaN where coordinate_mask marks it labelled")
    return coordinate_mask.any(-1)


def label_mask(
    batch: int,
    steps: int,
    *,
    every: int | None = None,
    fraction: float | None = None,
    burst: tuple[int, int] | None = None,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """``(B, T)`` booleans: the steps that carry a label. Exactly one rule is given.

    Args:
        batch: streams ``B``.
        steps: steps ``T``.
        every: label steps ``k - 1, 2k - 1, ...`` (every ``k``-th step, none before the first
            ``k``).
        fraction: label each step independently with probability ``p`` in ``[0, 1]``.
        burst: ``(length, period)``: label ``length`` consecutive steps at the end of every
            ``period`` steps (a calibration run now and then).
        generator: the randomness of ``fraction``.

    >>> label_mask(1, 8, burst=(2, 4)).int().tolist()
    [[0, 0, 1, 1, 0, 0, 1, 1]]
    >>> label_mask(1, 4, every=2, fraction=0.5)
    Traceback (most recent call last):
        ...
    ValueError: label_mask: give exactly one of every, fraction, burst; got every=2, fraction=0.5, burst=None
    """
    rules = {"every": every, "fraction": fraction, "burst": burst}
    if sum(value is not None for value in rules.values()) != 1:
        given = ", ".join(f"{name}={value!r}" for name, value in rules.items())
        raise ValueError(f"label_mask: give exactly one of every, fraction, burst; got {given}")
    time = torch.arange(steps)
    if every is not None:
        _check_positive("every", every)
        row = (time + 1) % every == 0
    elif burst is not None:
        length, period = burst
        _check_positive("burst period", period)
        if not 0 <= length <= period:
            raise ValueError(f"burst: expected 0 <= length <= period, got {burst!r}")
        row = time % period >= period - length
    else:
        assert fraction is not None
        if not 0.0 <= fraction <= 1.0:
            raise ValueError(f"fraction: expected a probability in [0, 1], got {fraction!r}")
        return torch.rand(batch, steps, generator=generator) < fraction
    return row.expand(batch, steps).clone()


def with_labels(stream: TensorDictBase, mask: torch.Tensor, key: str = LABEL_KEY) -> TensorDictBase:
    """A copy of ``stream`` with ``state`` where ``mask`` is true and NaN elsewhere, under ``key``.

    The stream's own ``state`` (the full truth) stays, for evaluation only.

    Args:
        stream: a stream TensorDict of batch ``[B, T]`` with ``state``.
        mask: ``(B, T)`` booleans, true at the labelled steps (:func:`label_mask`).
        key: where the labels are written.

    >>> from tensordict import TensorDict
    >>> stream = TensorDict({"state": torch.ones(1, 3, 2)}, [1, 3])
    >>> with_labels(stream, torch.tensor([[True, False, False]]))["label"][0, :, 0].tolist()
    [1.0, nan, nan]
    """
    if "state" not in stream.keys():
        raise KeyError("with_labels: the stream has no 'state' to take labels from")
    if mask.shape != stream.batch_size:
        raise ValueError(f"mask: expected shape {tuple(stream.batch_size)}, got {tuple(mask.shape)}")
    state = stream.get("state")
    labels = torch.where(mask.unsqueeze(-1).to(state.device), state, torch.full_like(state, float("nan")))
    out = stream.clone(recurse=False)
    out.set(key, labels)
    return out


def _check_positive(name: str, value: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name}: expected a positive int, got {value!r}")
