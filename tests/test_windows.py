"""Tests of rolling windows and recorded streams (oldpf_td.data.windows).

``RollingWindows`` must cover a ``[B, T]`` stream in order, contiguously, with
a short final window and a resumable start; ``load_stream`` must read the three
supported file types into ``[B, T]`` TensorDicts and refuse bad files with
messages that name the problem.
"""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from oldpf_td.data.windows import RollingWindows, load_stream, save_stream


def _stream(batch: int = 2, steps: int = 23, dy: int = 3, with_state: bool = True) -> TensorDict:
    """A stream whose entries encode their own (b, t) position, so order is checkable."""
    b = torch.arange(batch, dtype=torch.float32).view(batch, 1, 1)
    t = torch.arange(steps, dtype=torch.float32).view(1, steps, 1)
    obs = (1000 * b + t).expand(batch, steps, dy) + 0.1 * torch.arange(dy)
    entries = {"observation": obs.clone()}
    if with_state:
        entries["state"] = -(1000 * b + t).expand(batch, steps, 2).clone()
    return TensorDict(entries, batch_size=[batch, steps])


# --- RollingWindows ----------------------------------------------------------------------------


@pytest.mark.parametrize("steps, length", [(23, 5), (20, 5), (7, 10), (1, 1), (9, 1), (10, 10)])
def test_windows_cover_the_stream_in_order(steps: int, length: int) -> None:
    stream = _stream(steps=steps)
    windows = RollingWindows(stream, length)
    chunks = list(windows)
    assert len(windows) == len(chunks) == math.ceil(steps / length)
    sizes = [w.batch_size[1] for w in chunks]
    # every window but the last has length L; the last holds the remainder (kept, not dropped)
    assert all(s == length for s in sizes[:-1])
    assert sizes[-1] == steps - length * (len(chunks) - 1)
    assert 1 <= sizes[-1] <= length
    for w in chunks:
        assert w.batch_size[0] == 2
        assert set(w.keys()) == {"observation", "state"}
    # concatenating the windows gives the stream back, in order, every step exactly once
    joined = torch.cat([w["observation"] for w in chunks], dim=1)
    assert torch.equal(joined, stream["observation"])
    assert torch.equal(torch.cat([w["state"] for w in chunks], dim=1), stream["state"])


def test_short_final_window_is_the_tail() -> None:
    stream = _stream(steps=23)
    last = list(RollingWindows(stream, 10))[-1]
    assert last.batch_size == torch.Size([2, 3])
    assert last["observation"][0, :, 0].tolist() == [20.0, 21.0, 22.0]
    assert last["observation"][1, :, 0].tolist() == [1020.0, 1021.0, 1022.0]


@pytest.mark.parametrize("start", [0, 1, 2, 4])
def test_start_window_skips_the_first_windows(start: int) -> None:
    stream = _stream(steps=23)
    full = list(RollingWindows(stream, 5))
    resumed = RollingWindows(stream, 5, start_window=start)
    chunks = list(resumed)
    assert len(resumed) == len(chunks) == len(full) - start
    for a, b in zip(chunks, full[start:], strict=True):
        assert torch.equal(a["observation"], b["observation"])
    if chunks:
        assert chunks[0]["observation"][0, 0, 0].item() == 5 * start


def test_start_window_past_the_end_yields_nothing() -> None:
    windows = RollingWindows(_stream(steps=23), 5, start_window=5)
    assert len(windows) == 0
    assert list(windows) == []


def test_windows_are_reiterable() -> None:
    windows = RollingWindows(_stream(steps=12), 5)
    first = [w["observation"].clone() for w in windows]
    second = [w["observation"] for w in windows]
    assert len(first) == len(second) == 3
    assert all(torch.equal(a, b) for a, b in zip(first, second, strict=True))


@pytest.mark.parametrize("length", [0, -3, 2.5, "10", None])
def test_bad_window_length_raises(length) -> None:
    with pytest.raises(ValueError, match="window_length"):
        RollingWindows(_stream(), length)


def test_windows_need_a_two_dimensional_batch() -> None:
    flat = TensorDict({"observation": torch.zeros(5, 2)}, batch_size=[5])
    with pytest.raises(ValueError, match=r"\[B, T\]"):
        RollingWindows(flat, 2)
    with pytest.raises(ValueError, match=r"\[B, T\]"):
        RollingWindows({"observation": torch.zeros(1, 5, 2)}, 2)  # a plain dict is not a TensorDict


def test_windows_refuse_an_empty_stream() -> None:
    empty = TensorDict({"observation": torch.zeros(2, 0, 3)}, batch_size=[2, 0])
    with pytest.raises(ValueError, match="no time steps"):
        RollingWindows(empty, 2)


# --- save_stream / load_stream -----------------------------------------------------------------


def test_pt_round_trip(tmp_path) -> None:
    stream = _stream(batch=3, steps=11)
    path = tmp_path / "stream.pt"
    save_stream(stream, path)
    loaded = load_stream(path, obs_dim=3)
    assert isinstance(loaded, TensorDict)
    assert loaded.batch_size == torch.Size([3, 11])
    assert set(loaded.keys()) == {"observation", "state"}
    assert torch.equal(loaded["observation"], stream["observation"])
    assert torch.equal(loaded["state"], stream["state"])


def test_pt_dtype_is_applied(tmp_path) -> None:
    path = tmp_path / "stream.pt"
    save_stream(_stream(steps=4), path)
    loaded = load_stream(path, dtype=torch.float64)
    assert loaded["observation"].dtype == torch.float64
    assert loaded["state"].dtype == torch.float64


def test_pt_two_dimensional_observation_gets_a_batch(tmp_path) -> None:
    path = tmp_path / "single.pt"
    torch.save({"observation": torch.randn(6, 2), "state": torch.randn(6, 4)}, path)
    loaded = load_stream(path, obs_dim=2)
    assert loaded.batch_size == torch.Size([1, 6])
    assert loaded["state"].shape == (1, 6, 4)


def test_pt_without_observation_raises(tmp_path) -> None:
    path = tmp_path / "bad.pt"
    torch.save({"state": torch.randn(1, 5, 2)}, path)
    with pytest.raises(ValueError, match="observation"):
        load_stream(path)
    torch.save(torch.randn(1, 5, 2), path)  # a bare tensor, not a dict
    with pytest.raises(ValueError, match="expected a dict"):
        load_stream(path)


def test_pt_state_batch_mismatch_raises(tmp_path) -> None:
    path = tmp_path / "mismatch.pt"
    torch.save({"observation": torch.randn(2, 5, 2), "state": torch.randn(2, 4, 2)}, path)
    with pytest.raises(ValueError, match=r"'state'.*does not match"):
        load_stream(path)


def test_npy_two_dimensional(tmp_path) -> None:
    array = np.arange(14, dtype=np.float64).reshape(7, 2)
    path = tmp_path / "obs.npy"
    np.save(path, array)
    loaded = load_stream(path, obs_dim=2)
    assert loaded.batch_size == torch.Size([1, 7])
    assert list(loaded.keys()) == ["observation"]
    assert loaded["observation"].dtype == torch.float32
    assert torch.equal(loaded["observation"][0], torch.as_tensor(array, dtype=torch.float32))


def test_npy_three_dimensional(tmp_path) -> None:
    array = np.random.default_rng(0).normal(size=(3, 5, 4))
    path = tmp_path / "obs.npy"
    np.save(path, array)
    loaded = load_stream(path, obs_dim=4, dtype=torch.float64)
    assert loaded.batch_size == torch.Size([3, 5])
    assert torch.equal(loaded["observation"], torch.as_tensor(array))


@pytest.mark.parametrize("shape", [(5,), (2, 3, 4, 1)])
def test_npy_wrong_rank_raises(tmp_path, shape) -> None:
    path = tmp_path / "obs.npy"
    np.save(path, np.zeros(shape))
    with pytest.raises(ValueError, match=r"\(T, d_y\) or \(B, T, d_y\)"):
        load_stream(path)


def test_wrong_obs_dim_raises(tmp_path) -> None:
    path = tmp_path / "obs.npy"
    np.save(path, np.zeros((7, 2)))
    with pytest.raises(ValueError, match="dimension 3"):
        load_stream(path, obs_dim=3)


def test_csv_with_missing_cells(tmp_path) -> None:
    path = tmp_path / "obs.csv"
    path.write_text("# rss, bearing\n1.0,2.0\n3.5,\nnan,nan\n,\n-1,0.25\n")
    loaded = load_stream(path, obs_dim=2)
    assert loaded.batch_size == torch.Size([1, 5])
    obs = loaded["observation"][0]
    assert obs[0].tolist() == [1.0, 2.0]
    assert obs[1, 0].item() == 3.5 and math.isnan(obs[1, 1].item())
    assert torch.isnan(obs[2]).all() and torch.isnan(obs[3]).all()  # missing rows stay NaN
    assert obs[4].tolist() == [-1.0, 0.25]


def test_csv_single_column_and_single_row(tmp_path) -> None:
    column = tmp_path / "column.csv"
    column.write_text("1\n2\n3\n")
    assert load_stream(column, obs_dim=1)["observation"].shape == (1, 3, 1)
    row = tmp_path / "row.csv"
    row.write_text("1,2,3\n")
    assert load_stream(row, obs_dim=3)["observation"].shape == (1, 1, 3)


def test_csv_wrong_obs_dim_raises(tmp_path) -> None:
    path = tmp_path / "obs.csv"
    path.write_text("1,2,3\n4,5,6\n")
    with pytest.raises(ValueError, match=r"dimension 2.*\(1, 2, 3\)"):
        load_stream(path, obs_dim=2)


def test_unknown_suffix_raises(tmp_path) -> None:
    path = tmp_path / "obs.txt"
    path.write_text("1,2\n")
    with pytest.raises(ValueError, match=r"unsupported file type '\.txt'"):
        load_stream(path)


def test_missing_file_raises(tmp_path) -> None:
    path = tmp_path / "nowhere.npy"
    with pytest.raises(FileNotFoundError, match=r"nowhere\.npy"):
        load_stream(path)


def test_loaded_stream_feeds_rolling_windows(tmp_path) -> None:
    path = tmp_path / "obs.npy"
    np.save(path, np.arange(26, dtype=np.float32).reshape(13, 2))
    windows = list(RollingWindows(load_stream(path, obs_dim=2), 4))
    assert [w.batch_size[1] for w in windows] == [4, 4, 4, 1]
    assert windows[-1]["observation"][0, 0].tolist() == [24.0, 25.0]


@pytest.mark.parametrize("start", [-1, 1.5, None])
def test_bad_start_window_raises(start) -> None:
    # a negative start used to yield an empty window first (stream[:, -L:0]) and a wrong len()
    with pytest.raises(ValueError, match="start_window"):
        RollingWindows(_stream(), 5, start_window=start)


def test_csv_ragged_rows_raise(tmp_path) -> None:
    path = tmp_path / "ragged.csv"
    path.write_text("1,2\n3\n")
    with pytest.raises(ValueError, match="line 2"):
        load_stream(path)


def test_csv_non_numeric_cell_raises(tmp_path) -> None:
    path = tmp_path / "header.csv"
    path.write_text("rss,bearing\n1,2\n3,4\n")
    with pytest.raises(ValueError, match=r"header\.csv"):
        load_stream(path)


def test_pt_saved_tensordict_loads_or_raises_a_clear_error(tmp_path) -> None:
    stream = _stream(steps=5)
    path = tmp_path / "td.pt"
    torch.save(stream, path)
    try:
        loaded = load_stream(path)
    except ValueError as err:
        assert "td.pt" in str(err)
    else:
        assert torch.equal(loaded["observation"], stream["observation"])


# --- every loader's error names the file -------------------------------------------------------


def _write(path, content: bytes):
    path.write_bytes(content)
    return path


def test_npy_of_junk_bytes_is_named_and_not_unpickled(tmp_path) -> None:
    path = _write(tmp_path / "junk.npy", b"\x00 these are not numpy bytes " * 8)
    with pytest.raises(ValueError, match=r"junk\.npy: not a \.npy file \(no numpy header\)") as info:
        load_stream(path)
    assert "pickle" not in str(info.value)  # numpy's message suggested allow_pickle


def test_npy_of_python_objects_is_refused_without_unpickling(tmp_path) -> None:
    path = tmp_path / "objects.npy"
    np.save(path, np.array([{"a": 1}, None], dtype=object), allow_pickle=True)
    with pytest.raises(ValueError, match=r"objects\.npy: an array of Python objects, not numbers"):
        load_stream(path)


def test_npy_of_strings_truncated_or_zipped_is_named(tmp_path) -> None:
    strings = tmp_path / "strings.npy"
    np.save(strings, np.array(["1.0", "2.0"]))
    with pytest.raises(ValueError, match=r"strings\.npy: 'observation' is an array of dtype <U3"):
        load_stream(strings)
    truncated = tmp_path / "half.npy"
    np.save(truncated, np.zeros((100, 2)))
    truncated.write_bytes(truncated.read_bytes()[:300])
    with pytest.raises(ValueError, match=r"half\.npy: unreadable \.npy array \(.*200 elements"):
        load_stream(truncated)
    zipped = tmp_path / "zipped.npy"
    with zipped.open("wb") as handle:
        np.savez(handle, observation=np.zeros((3, 2)))
    with pytest.raises(ValueError, match=r"zipped\.npy: a \.npz archive, not one \.npy array"):
        load_stream(zipped)


def test_binary_csv_and_non_numeric_pt_entries_are_named(tmp_path) -> None:
    with pytest.raises(ValueError, match=r"bytes\.csv: not a text file"):
        load_stream(_write(tmp_path / "bytes.csv", bytes(range(256))))
    text = tmp_path / "text.pt"
    torch.save({"observation": "1, 2, 3"}, text)
    with pytest.raises(ValueError, match=r"text\.pt: 'observation' is not an array of numbers \(a str\)"):
        load_stream(text)
    complex_pt = tmp_path / "complex.pt"
    torch.save({"observation": torch.zeros(3, 2, dtype=torch.complex64)}, complex_pt)
    with pytest.raises(ValueError, match=r"complex\.pt: 'observation' holds complex values"):
        load_stream(complex_pt)
    with pytest.raises(ValueError, match=r"junk\.pt: cannot read it as a dict of tensors"):
        load_stream(_write(tmp_path / "junk.pt", b"not a torch file"))


def test_a_folder_or_an_unreadable_file_is_named(tmp_path, monkeypatch) -> None:
    folder = tmp_path / "folder.csv"
    folder.mkdir()
    with pytest.raises(ValueError, match=r"folder\.csv: not a file"):
        load_stream(folder)

    def denied(self, *args, **kwargs):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(Path, "read_text", denied)  # chmod does not stop root
    with pytest.raises(OSError, match=r"locked\.csv: cannot read it \(Permission denied\)"):
        load_stream(_write(tmp_path / "locked.csv", b"1,2\n"))


def test_save_stream_writes_whole_pt_files_only(tmp_path) -> None:
    stream = _stream(steps=6)
    with pytest.raises(ValueError, match=r"stream\.npy: save_stream writes \.pt files"):
        save_stream(stream, tmp_path / "stream.npy")
    save_stream(stream, tmp_path / "stream.pt")
    save_stream(_stream(steps=9), tmp_path / "stream.pt")  # replaced, no temporary left behind
    assert [p.name for p in tmp_path.iterdir()] == ["stream.pt"]
    assert load_stream(tmp_path / "stream.pt").batch_size == torch.Size([2, 9])


def test_as_stream_converts_float64_arrays_to_the_models_dtype_and_the_filter_takes_them() -> None:
    from oldpf_td import as_stream, build_filter
    from oldpf_td.modules.linear_gaussian import identity_measurement, random_walk_dynamics
    from oldpf_td.modules.priors import GaussianPrior

    pf = build_filter(
        dynamics=random_walk_dynamics(2),
        measurement=identity_measurement(2),
        prior=GaussianPrior(torch.zeros(2), torch.eye(2)),
        num_particles=16,
    )
    y = np.random.default_rng(0).normal(size=(30, 2))  # float64, as numpy makes it
    y[4] = np.nan  # a missing measurement stays one
    stream = as_stream(y, states=y[:, :1].tolist(), like=pf)
    assert stream.batch_size == torch.Size([1, 30]) and stream["observation"].dtype == torch.float32
    np.testing.assert_array_equal(stream["observation"][0].numpy(), y.astype(np.float32))
    assert stream["state"].shape == (1, 30, 1)
    with pytest.raises(ValueError, match=r"expected dtype torch\.float32"):
        pf.filter(TensorDict({"observation": torch.as_tensor(y)[None]}, [1, 30]))  # what as_stream spares
    outputs, _ = pf.filter(stream)
    assert bool(torch.isfinite(outputs["log_evidence"]).all())
    assert as_stream(torch.as_tensor(y), dtype=torch.float64)["observation"].dtype == torch.float64
    assert as_stream(np.arange(6).reshape(2, 3, 1))["observation"].shape == (2, 3, 1)


def test_as_stream_copies_its_input_and_takes_a_read_only_array_without_a_warning() -> None:
    from oldpf_td import as_stream

    recording = np.arange(5.0)
    recording.flags.writeable = False  # as a pandas column's to_numpy() can be
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        stream = as_stream(recording, dtype=torch.float64)
    writable = np.arange(5.0)
    copied = as_stream(writable, dtype=torch.float64)
    writable[0] = 99.0
    assert copied["observation"][0, 0, 0].item() == 0.0 and stream["observation"][0, 4, 0].item() == 4.0


@pytest.mark.parametrize(
    ("observations", "states", "message"),
    [
        (np.array([1e300, 0.0]), None, "'observation' holds 1e\\+300, which overflows torch.float32"),
        (np.zeros((2, 3, 4, 1)), None, r"shape \(T,\), \(T, d\) or \(B, T, d\), got \(2, 3, 4, 1\)"),
        (np.zeros((5, 2)), np.zeros((4, 2)), r"'state' has \(B, T\) \(1, 4\), the observations \(1, 5\)"),
        (np.array([[1.0, np.nan]]), None, "partly NaN"),
        (np.array(["a", "b"]), None, "expected real numbers"),
    ],
)
def test_as_stream_refuses_what_the_filter_would_refuse_naming_it(observations, states, message) -> None:
    from oldpf_td import as_stream

    with pytest.raises(ValueError, match=message):
        as_stream(observations, states)
