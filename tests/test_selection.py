"""Tests of the causal evidence selection (oldpf_td.addons.selection) and the per-stream evidence it reads."""

from __future__ import annotations

import pytest
import torch

from oldpf_td.addons.selection import followed_windows, select_by_evidence, window_scores_from_errors


def _brute_force(evidence, errors, window_length, candidates, forget):
    groups, windows = evidence.shape[0] // candidates, evidence.shape[1]
    selected = torch.empty(groups, errors.shape[1], dtype=errors.dtype)
    choices = torch.empty(groups, windows, dtype=torch.long)
    for g in range(groups):
        for k in range(windows):
            scores = [
                sum(forget ** (k - 1 - j) * float(evidence[g * candidates + c, j]) for j in range(k))
                for c in range(candidates)
            ]
            best = max(range(candidates), key=lambda c: (scores[c], -c))
            choices[g, k] = best
            steps = slice(k * window_length, (k + 1) * window_length)
            selected[g, steps] = errors[g * candidates + best, steps]
    return selected, choices


@pytest.mark.parametrize("forget", [1.0, 0.9, 0.3])
def test_selection_equals_a_brute_force_loop(forget: float) -> None:
    gen = torch.Generator().manual_seed(0)
    candidates, groups, windows, length = 3, 4, 7, 5
    evidence = torch.randn(groups * candidates, windows, generator=gen, dtype=torch.float64)
    errors = torch.rand(groups * candidates, windows * length - 2, generator=gen)  # short last window
    out = select_by_evidence(evidence, errors, length, candidates, forget)
    expected_errors, expected_choices = _brute_force(evidence, errors, length, candidates, forget)
    assert torch.equal(out.choices, expected_choices)
    assert torch.equal(out.errors, expected_errors)
    assert out.choices[:, 0].eq(0).all()


def test_selection_is_causal() -> None:
    gen = torch.Generator().manual_seed(1)
    evidence = torch.randn(6, 10, generator=gen)
    errors = torch.rand(6, 50, generator=gen)
    changed = evidence.clone()
    changed[:, 6:] = torch.randn(6, 4, generator=gen) * 100.0  # only windows 6.. differ
    first = select_by_evidence(evidence, errors, 5, 3)
    second = select_by_evidence(changed, errors, 5, 3)
    assert torch.equal(first.choices[:, :7], second.choices[:, :7])  # window 6 reads windows 0-5


def test_selection_errors_name_the_problem() -> None:
    evidence, errors = torch.zeros(4, 3), torch.zeros(4, 6)
    with pytest.raises(ValueError, match="multiple of candidates=3"):
        select_by_evidence(evidence, errors, 2, 3)
    with pytest.raises(ValueError, match="forget"):
        select_by_evidence(evidence, errors, 2, 2, forget=0.0)
    with pytest.raises(ValueError, match="exceed 3 windows of 1 steps"):
        select_by_evidence(evidence, errors, 1, 2)
    nan = evidence.clone()
    nan[1, 2] = float("nan")
    with pytest.raises(ValueError, match=r"NaN at \(row, window\) = \(1, 2\)"):
        select_by_evidence(nan, errors, 2, 2)
    with pytest.raises(ValueError, match="must share B"):
        select_by_evidence(evidence, torch.zeros(3, 6), 2, 2)


def test_window_scores_are_minus_the_mean_error_of_each_window() -> None:
    errors = torch.rand(3, 23, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    scores = window_scores_from_errors(errors, 5)
    expected = torch.stack([-errors[:, k * 5 : (k + 1) * 5].mean(-1) for k in range(5)], -1)
    torch.testing.assert_close(scores, expected)  # the last window holds the remaining 3 steps


def test_followed_windows_read_the_chosen_candidate_of_each_window() -> None:
    gen = torch.Generator().manual_seed(2)
    candidates, groups, windows = 3, 4, 6
    values = torch.randn(groups * candidates, windows, generator=gen)
    choices = torch.randint(candidates, (groups, windows), generator=gen)
    out = followed_windows(values, choices)
    expected = torch.tensor(
        [[float(values[g * candidates + choices[g, k], k]) for k in range(windows)] for g in range(groups)]
    )
    assert torch.equal(out, expected)
    with pytest.raises(ValueError, match="must share K"):
        followed_windows(values, choices[:, :-1])
    with pytest.raises(ValueError, match="not a multiple of the 5 groups"):
        followed_windows(values, torch.zeros(5, windows, dtype=torch.long))
    with pytest.raises(ValueError, match=r"choices must lie in 0 \.\. 2"):
        followed_windows(values, choices + 1)
