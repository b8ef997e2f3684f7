"""RunningObservationNorm: running statistics against brute force, causality, mapping, errors."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from oldpf_td.data.normalisation import RunningObservationNorm
from oldpf_td.data.windows import RollingWindows


def _stream(seed: int = 0, batch: int = 3, steps: int = 47, width: int = 2) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    # Streams at different scales and offsets, as after a gain shift.
    scale = torch.tensor([1.0, 20.0, 0.1])[:batch, None, None]
    y = 5.0 + scale * torch.randn(batch, steps, width, generator=g, dtype=torch.float64)
    y[0, 3] = float("nan")  # a missing observation
    y[1, 20, 1] = float("nan")
    return TensorDict({"observation": y}, [batch, steps])


def _brute_force(y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per stream and dimension: nan-skipping mean and unbiased std of ``(B, T, d)``."""
    means, stds = (
        torch.empty(y.shape[0], y.shape[2], dtype=y.dtype),
        torch.empty(y.shape[0], y.shape[2], dtype=y.dtype),
    )
    for b in range(y.shape[0]):
        for d in range(y.shape[2]):
            values = y[b, :, d][~torch.isnan(y[b, :, d])]
            means[b, d], stds[b, d] = values.mean(), values.std()
    return means, stds


def test_running_statistics_equal_brute_force_over_the_windows_seen() -> None:
    stream = _stream()
    norm = RunningObservationNorm(torch.zeros(2), torch.ones(2))
    y = stream.get("observation")
    for k, window in enumerate(RollingWindows(stream, 10)):
        norm.update(window)
        seen = y[:, : min((k + 1) * 10, y.shape[1])]
        mean, std = _brute_force(seen)
        stats = norm.statistics()
        torch.testing.assert_close(stats["mean"], mean, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(stats["std"], std, rtol=1e-12, atol=1e-12)
        assert stats["count"].tolist() == (~torch.isnan(seen)).sum(1).double().tolist()


def test_each_window_is_mapped_with_the_past_only_onto_the_reference() -> None:
    stream = _stream()
    reference_mean, reference_std = torch.tensor([1.0, -2.0]), torch.tensor([0.5, 3.0])
    norm = RunningObservationNorm(reference_mean, reference_std)
    windows = list(RollingWindows(stream, 10))
    y = stream.get("observation")
    assert norm(windows[0]) is windows[0]  # nothing seen yet
    for k, window in enumerate(windows):
        mapped = norm(window).get("observation")
        if k > 0:
            mean, std = _brute_force(y[:, : k * 10])  # windows 0 .. k-1 only
            expected = (
                reference_mean.double()
                + reference_std.double() * (window.get("observation") - mean[:, None]) / std[:, None]
            )
            torch.testing.assert_close(mapped, expected, rtol=1e-12, atol=1e-12, equal_nan=True)
        norm.update(window)
    # Seen through the final statistics, the whole stream has the reference statistics.
    mean, std = _brute_force(norm(TensorDict({"observation": y}, y.shape[:2])).get("observation"))
    torch.testing.assert_close(mean, reference_mean.double().expand(3, 2), rtol=0, atol=1e-12)
    torch.testing.assert_close(std, reference_std.double().expand(3, 2), rtol=0, atol=1e-12)


def test_a_future_window_does_not_change_the_mapping_of_the_past() -> None:
    stream, changed = _stream(), _stream()
    changed.get("observation")[:, 40:] *= 100.0  # window 4 on
    outputs = []
    for s in (stream, changed):
        norm = RunningObservationNorm(torch.zeros(2), torch.ones(2))
        mapped = []
        for window in RollingWindows(s, 10):
            mapped.append(norm(window).get("observation"))
            norm.update(window)
        outputs.append(torch.cat(mapped, 1))
    torch.testing.assert_close(
        outputs[0][:, :40], outputs[1][:, :40], equal_nan=True
    )  # windows 0-3 saw none of it
    assert not torch.allclose(outputs[0][:, 40:], outputs[1][:, 40:])


def test_only_the_chosen_dimensions_are_mapped_and_missing_values_stay_missing() -> None:
    stream = _stream()
    norm = RunningObservationNorm(torch.zeros(2), torch.ones(2), dims=[1])
    first, second = list(RollingWindows(stream, 25))
    norm.update(first)
    out = norm(second).get("observation")
    torch.testing.assert_close(out[..., 0], second.get("observation")[..., 0])
    assert not torch.allclose(out[..., 1], second.get("observation")[..., 1], equal_nan=True)
    second.get("observation")[2, 4, 1] = float("nan")
    out = norm(second).get("observation")
    assert torch.isnan(out[2, 4, 1]) and torch.isnan(out).sum() == 1


def test_state_dict_round_trip_restores_the_mapping() -> None:
    stream = _stream()
    first, second, _ = list(RollingWindows(stream, 20))
    norm = RunningObservationNorm(torch.zeros(2), torch.ones(2))
    norm.update(first)
    restored = RunningObservationNorm(torch.zeros(2), torch.ones(2))
    restored.load_state_dict(norm.state_dict())
    torch.testing.assert_close(
        restored(second).get("observation"), norm(second).get("observation"), equal_nan=True
    )


def test_bad_inputs_are_named() -> None:
    with pytest.raises(ValueError, match="shape \\(d_y,\\)"):
        RunningObservationNorm(torch.zeros(2), torch.ones(3))
    with pytest.raises(ValueError, match="reference_std must be positive"):
        RunningObservationNorm(torch.zeros(2), torch.tensor([1.0, 0.0]))
    with pytest.raises(ValueError, match="dims must be distinct"):
        RunningObservationNorm(torch.zeros(2), torch.ones(2), dims=[2])
    with pytest.raises(ValueError, match="min_count must be >= 2"):
        RunningObservationNorm(torch.zeros(2), torch.ones(2), min_count=1)
    norm = RunningObservationNorm(torch.zeros(2), torch.ones(2))
    with pytest.raises(KeyError, match="'observation'"):
        norm(TensorDict({"y": torch.zeros(1, 3, 2)}, [1, 3]))
    with pytest.raises(ValueError, match="expected shape \\(B, L, 2\\)"):
        norm(TensorDict({"observation": torch.zeros(1, 3, 3)}, [1, 3]))
    norm.update(TensorDict({"observation": torch.zeros(2, 3, 2)}, [2, 3]))
    with pytest.raises(ValueError, match="expected 2 streams"):
        norm(TensorDict({"observation": torch.zeros(1, 3, 2)}, [1, 3]))
    with pytest.raises(RuntimeError, match="call update first"):
        RunningObservationNorm(torch.zeros(2), torch.ones(2)).statistics()
