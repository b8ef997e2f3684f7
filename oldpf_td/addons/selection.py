"""Causal selection among candidate filters by their evidence (ELBO) on the stream.

When the ELBO's landscape has several basins, gradient steps from one start stay in its
basin. Running several candidate filters on the same stream (different starts, or different
fixed models: the rows of one ensemble) and following, window by window, the candidate whose
ELBO has been best so far reaches the best basin without ground truth. The choice for window
``k`` uses the windows before ``k`` only, so the selected estimates are an online filter's.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from oldpf_td.checks import check_integer

__all__ = ["Selection", "followed_windows", "select_by_evidence", "window_scores_from_errors"]


@dataclass
class Selection:
    """The outcome of :func:`select_by_evidence`.

    Attributes:
        errors: per-step errors of the selected candidates ``(G, T)``.
        choices: the candidate followed in each window ``(G, K)`` (0 to ``C - 1``).
        scores: the discounted evidence each choice was made on ``(G, K, C)``.
    """

    errors: torch.Tensor
    choices: torch.Tensor
    scores: torch.Tensor


def select_by_evidence(
    evidence: torch.Tensor,
    errors: torch.Tensor,
    window_length: int,
    candidates: int,
    forget: float = 0.9,
) -> Selection:
    """Follow, in each window, the candidate with the best discounted ELBO over earlier windows.

    Rows come in groups of ``candidates`` consecutive rows (``G = B / C`` groups: one stream
    each, seen by ``C`` candidate filters). For window ``k`` of group ``g`` the candidate
    ``argmax_c sum_{j<k} forget**(k-1-j) evidence[g C + c, j]`` is followed (candidate 0 in
    window 0, and on ties the lowest index).

    Args:
        evidence: each row's ELBO per window ``(B, K)`` (:attr:`OnlineResult.evidence`).
        errors: each row's per-step errors ``(B, T)``, ``T <= K * window_length``.
        window_length: ``L``, steps per window.
        candidates: ``C``, rows per group.
        forget: discount per window, in ``(0, 1]`` (1: the whole past counts equally).

    >>> evidence = torch.tensor([[-5.0, -5.0, -5.0], [-1.0, -1.0, -1.0]])
    >>> errors = torch.tensor([[9.0, 9.0, 9.0, 9.0, 9.0, 9.0], [1.0, 1.0, 1.0, 1.0, 1.0, 1.0]])
    >>> out = select_by_evidence(evidence, errors, window_length=2, candidates=2)
    >>> out.choices.tolist(), out.errors.tolist()
    ([[0, 1, 1]], [[9.0, 9.0, 1.0, 1.0, 1.0, 1.0]])
    """
    check_integer("window_length", window_length, 1)
    check_integer("candidates", candidates, 1)
    if not 0.0 < forget <= 1.0:
        raise ValueError(f"forget must lie in (0, 1], got {forget!r}")
    if evidence.dim() != 2 or errors.dim() != 2 or evidence.shape[0] != errors.shape[0]:
        raise ValueError(
            "evidence (B, K) and errors (B, T) must share B, got "
            f"{tuple(evidence.shape)} and {tuple(errors.shape)}"
        )
    rows, windows = evidence.shape
    if rows % candidates:
        raise ValueError(f"evidence: {rows} rows are not a multiple of candidates={candidates}")
    if errors.shape[1] > windows * window_length:
        raise ValueError(f"errors: {errors.shape[1]} steps exceed {windows} windows of {window_length} steps")
    if bool(torch.isnan(evidence).any()):
        where = tuple(torch.isnan(evidence).nonzero()[0].tolist())
        raise ValueError(f"evidence: NaN at (row, window) = {where}; every candidate must run every window")
    grouped = evidence.reshape(-1, candidates, windows).to(torch.float64)
    scores = torch.zeros(grouped.shape[0], windows, candidates, dtype=torch.float64)
    for k in range(1, windows):
        scores[:, k] = forget * scores[:, k - 1] + grouped[:, :, k - 1]
    choices = scores.argmax(-1)  # the first maximum: candidate 0 in window 0
    step_choice = choices.repeat_interleave(window_length, dim=1)[:, : errors.shape[1]]
    return Selection(errors=followed_windows(errors, step_choice), choices=choices, scores=scores)


def followed_windows(values: torch.Tensor, choices: torch.Tensor) -> torch.Tensor:
    """Each group's per-window value of the candidate it followed: ``(G, K)`` from ``(G C, K)``.

    ``values`` holds one row per candidate, in groups of ``C = values.shape[0] // G``
    consecutive rows, as :func:`select_by_evidence` reads them; ``choices`` is its
    :attr:`Selection.choices` ``(G, K)``. For instance the ELBO per window of the filter a
    several-starts method followed. The columns may be steps as well as windows (the
    selected errors of :func:`select_by_evidence`).

    >>> values = torch.tensor([[1.0, 2.0, 3.0], [10.0, 20.0, 30.0]])
    >>> followed_windows(values, torch.tensor([[0, 1, 1]])).tolist()
    [[1.0, 20.0, 30.0]]
    """
    if values.dim() != 2 or choices.dim() != 2 or values.shape[1] != choices.shape[1]:
        raise ValueError(
            "values (G C, K) and choices (G, K) must share K, got "
            f"{tuple(values.shape)} and {tuple(choices.shape)}"
        )
    groups, windows = choices.shape
    if values.shape[0] % groups:
        raise ValueError(
            f"values: {values.shape[0]} rows are not a multiple of the {groups} groups of choices"
        )
    candidates = values.shape[0] // groups
    if bool((choices < 0).any() or (choices >= candidates).any()):
        raise ValueError(f"choices must lie in 0 .. {candidates - 1} (the candidates per group)")
    per_group = values.reshape(groups, candidates, windows)
    return per_group.gather(1, choices.unsqueeze(1)).squeeze(1)


def window_scores_from_errors(errors: torch.Tensor, window_length: int) -> torch.Tensor:
    """Minus each row's mean error per window ``(B, K)``: a score for :func:`select_by_evidence`
    when the ground truth is known (the oracle's choice among candidates).

    >>> window_scores_from_errors(torch.tensor([[1.0, 3.0, 5.0]]), 2).tolist()
    [[-2.0, -5.0]]
    """
    check_integer("window_length", window_length, 1)
    rows, steps = errors.shape
    windows = -(-steps // window_length)
    padded = torch.full((rows, windows * window_length), float("nan"), dtype=errors.dtype)
    padded[:, :steps] = errors
    return -padded.reshape(rows, windows, window_length).nanmean(-1)
