"""Checkpoints for live use (oldpf_td.checkpoints, OnlineLearner.run).

- Integrity: a flipped bit in a checkpoint's particle data is refused by its checksum (the
  flipped payload itself still loads, silently, into other particles); a checkpoint of
  another format version, or one written before the header existed, is refused by name.
- Refusal by name: a checkpoint of another window length, number of streams or particles,
  filter structure, or another stream of the same shape is refused before anything is
  loaded, with one message listing each differing value, "saved X, given Y".
- Live streams: a run resumed over a recorded stream file that has grown since (same first
  steps, more of them) equals, bit for bit, the uninterrupted run over the longer stream.
"""

from __future__ import annotations

import io
import json
import math

import pytest
import torch
from tensordict import TensorDict

from oldpf_td.checkpoints import MAGIC, CheckpointError, SetupMismatchError, read_checkpoint
from oldpf_td.data.lgssm import lgssm_params, simulate_lgssm
from oldpf_td.data.windows import load_stream, save_stream
from oldpf_td.modules.filter import ParticleFilter
from oldpf_td.modules.nfdpf import nf_dpf
from oldpf_td.modules.priors import GaussianPrior
from oldpf_td.online import OnlineLearner, OnlineResult, Recording
from oldpf_td.optim import make_optimizer

D = 2


def _filter(num_particles: int = 16, hidden: tuple[int, ...] = (8,), seed: int = 0) -> ParticleFilter:
    torch.manual_seed(seed)
    prior = GaussianPrior(torch.zeros(D), torch.eye(D))
    return nf_dpf(D, D, prior, num_particles=num_particles, hidden=hidden)


def _stream(batch: int = 2, steps: int = 40, seed: int = 3) -> TensorDict:
    params = lgssm_params(D, "pretrain", "paper")
    return simulate_lgssm(params, batch, steps, generator=torch.Generator().manual_seed(seed))


def _learner(
    path, pf: ParticleFilter | None = None, window_length: int = 10, every: int = 1
) -> OnlineLearner:
    pf = _filter() if pf is None else pf
    optimizer = make_optimizer(pf.parameters(), "adam", lr=0.01)
    return OnlineLearner(
        pf,
        "ol_dpf",
        optimizer,
        window_length=window_length,
        records=Recording(checkpoint_path=path, checkpoint_every=every),
    )


def _interrupted(path, windows: int = 2) -> None:
    torch.manual_seed(1)
    _learner(path).run(_stream(), stop_after=windows)


def _state(pf: ParticleFilter) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in pf.state_dict().items()}


# --- integrity ---------------------------------------------------------------------------------


def _split(path) -> tuple[bytes, dict, bytes]:
    data = path.read_bytes()
    end = data.index(b"\n", len(MAGIC))
    return data[: len(MAGIC)], json.loads(data[len(MAGIC) : end]), data[end + 1 :]


def test_a_flipped_bit_in_the_particles_is_refused_by_its_checksum(tmp_path) -> None:
    path = tmp_path / "run.pt"
    _interrupted(path)
    magic, header, payload = _split(path)
    x = read_checkpoint(path)["particles"]["x"]
    where = payload.index(x.numpy().tobytes())  # the particles' storage, stored raw
    flipped = bytearray(payload)
    flipped[where + 101] ^= 0b0001_0000
    path.write_bytes(magic + json.dumps(header).encode() + b"\n" + bytes(flipped))
    # torch.load alone does not notice: the particles load, one value changed
    loaded = torch.load(io.BytesIO(bytes(flipped)), weights_only=True)["particles"]["x"]
    assert (loaded != x).sum().item() == 1
    pf = _filter(seed=5)
    before = _state(pf)
    with pytest.raises(CheckpointError, match=r"checkpoint .*run\.pt is corrupted: checksum mismatch"):
        _learner(path, pf).run(_stream(), resume=True)
    assert all(torch.equal(before[k], v) for k, v in _state(pf).items())  # nothing was loaded


def test_another_format_version_or_no_header_is_refused_by_name(tmp_path) -> None:
    path = tmp_path / "run.pt"
    _interrupted(path)
    magic, header, payload = _split(path)
    path.write_bytes(magic + json.dumps({**header, "format_version": 99}).encode() + b"\n" + payload)
    with pytest.raises(
        CheckpointError, match=r"run\.pt has format version 99; this oldpf_td reads format version 1"
    ):
        _learner(path).run(_stream(), resume=True)
    torch.save({"windows_done": 2}, path)  # a checkpoint as written before the header existed
    with pytest.raises(CheckpointError, match=r"run\.pt is unreadable: it does not start with the oldpf_td"):
        _learner(path).run(_stream(), resume=True)


# --- refusal by name ---------------------------------------------------------------------------


def _refusal(path, learner: OnlineLearner, stream: TensorDict) -> str:
    """The message of the refused resume; the learner's filter and the RNG are untouched."""
    before, rng = _state(learner.particle_filter), torch.get_rng_state()
    with pytest.raises(SetupMismatchError) as info:
        learner.run(stream, resume=True)
    assert all(torch.equal(before[k], v) for k, v in _state(learner.particle_filter).items())
    assert torch.equal(rng, torch.get_rng_state())
    message = str(info.value)
    assert message.startswith(f"checkpoint {path} was saved with another set-up or stream")
    return message


def _differences(message: str) -> list[str]:
    return [line.strip() for line in message.splitlines()[1:]]


def test_another_window_length_is_refused_by_name(tmp_path) -> None:
    path = tmp_path / "run.pt"
    _interrupted(path)
    message = _refusal(path, _learner(path, window_length=20), _stream())
    assert _differences(message) == ["window_length: saved 10, given 20"]


def test_another_number_of_streams_is_refused_by_name(tmp_path) -> None:
    path = tmp_path / "run.pt"
    _interrupted(path)
    message = _refusal(path, _learner(path), _stream(batch=3))
    assert _differences(message) == ["streams: saved 2, given 3"]


def test_another_number_of_particles_is_refused_by_name(tmp_path) -> None:
    path = tmp_path / "run.pt"
    _interrupted(path)
    message = _refusal(path, _learner(path, _filter(num_particles=32)), _stream())
    assert _differences(message) == ["particles: saved 16, given 32"]


def test_another_filter_structure_is_refused_by_name(tmp_path) -> None:
    path = tmp_path / "run.pt"
    _interrupted(path)
    message = _refusal(path, _learner(path, _filter(hidden=(12,))), _stream())
    (line,) = _differences(message)
    assert line.startswith("filter structure: saved ")
    name = next(k for k, v in _filter().state_dict().items() if v.dim() == 2 and v.shape[0] == 8)
    columns = _filter().state_dict()[name].shape[1]
    assert f"{name!r} saved (8, {columns}) float32, given (12, {columns}) float32" in line


def test_another_stream_of_the_same_shape_is_refused_by_name(tmp_path) -> None:
    path = tmp_path / "run.pt"
    _interrupted(path)
    message = _refusal(path, _learner(path), _stream(seed=4))
    (line,) = _differences(message)
    assert line.startswith("stream (sha256 of the observations of the 2 windows done): saved ")
    # a change after the windows done is the live case, not another stream: accepted
    later = _stream()
    later["observation"][:, 25:] += 1.0
    torch.manual_seed(1)
    _learner(path).run(later, resume=True)


def test_every_difference_is_listed_in_one_message(tmp_path) -> None:
    path = tmp_path / "run.pt"
    _interrupted(path)
    learner = _learner(path, _filter(num_particles=8))
    learner.grad_clip = 5.0
    message = _refusal(path, learner, _stream(steps=15))
    assert _differences(message) == [
        "particles: saved 16, given 8",
        "grad_clip: saved None, given 5.0",
        "stream steps: saved 20 consumed, given 15 (fewer than the checkpoint saw)",
    ]


# --- live streams ------------------------------------------------------------------------------


def _assert_same_run(
    a: OnlineResult, b: OnlineResult, learner_a: OnlineLearner, learner_b: OnlineLearner
) -> None:
    assert torch.equal(a.errors, b.errors) and torch.equal(a.evidence, b.evidence)
    strip = [[{k: v for k, v in m.items() if k != "wall_time"} for m in r.metrics] for r in (a, b)]
    assert strip[0] == strip[1]
    assert all(
        torch.equal(v, _state(learner_b.particle_filter)[k])
        for k, v in _state(learner_a.particle_filter).items()
    )
    assert torch.equal(a.particles["x"], b.particles["x"])
    assert torch.equal(a.particles["log_weight"], b.particles["log_weight"])
    moments_a, moments_b = (
        learner_a.optimizer.state_dict()["state"],
        learner_b.optimizer.state_dict()["state"],
    )
    assert all(torch.equal(moments_a[i]["exp_avg_sq"], moments_b[i]["exp_avg_sq"]) for i in moments_a)


LIVE_STEPS = 300


@pytest.fixture(scope="module")
def uninterrupted() -> tuple[TensorDict, OnlineResult, OnlineLearner]:
    """One stream of 300 steps and the uninterrupted run over it (shared: it takes seconds)."""
    full = _stream(batch=1, steps=LIVE_STEPS, seed=8)
    learner = _learner(None)
    torch.manual_seed(1)
    return full, learner.run(full), learner


@pytest.mark.parametrize("lengths, every", [((200, 300), 7), ((100, 130, 200, 300), 1)])
def test_a_grown_recording_continues_as_the_uninterrupted_run(
    tmp_path, uninterrupted, lengths, every
) -> None:
    """The recording grows between runs (a file rewritten with more steps); each run resumes
    with the file as it is then. With ``every = 7`` the first run's last checkpoint is its last
    window's (200 steps = 20 windows), not a multiple of ``every``."""
    full, reference, reference_learner = uninterrupted
    recording, path = tmp_path / "live.pt", tmp_path / "run.pt"
    learner = _learner(path, every=every)
    for steps in lengths:
        save_stream(full[:, :steps], recording)
        stream = load_stream(recording)
        assert stream.batch_size == (1, steps)
        torch.manual_seed(1 if steps == lengths[0] else 12345)  # resumed: the RNG state is the checkpoint's
        result = learner.run(stream, resume=True)
        assert read_checkpoint(path)["windows_done"] == steps // 10
        assert len(result.metrics) == steps // 10
    _assert_same_run(reference, result, reference_learner, learner)


def test_a_fresh_process_resumes_a_grown_recording(tmp_path) -> None:
    """The second run starts from a new filter and optimiser (another seed), as a restarted
    process would: everything comes from the checkpoint."""
    full = _stream(steps=60, seed=8)
    reference_learner = _learner(None)
    torch.manual_seed(1)
    reference = reference_learner.run(full)
    path = tmp_path / "run.pt"
    first = _learner(path, every=4)
    torch.manual_seed(1)
    first.run(full[:, :40])
    learner = _learner(path, _filter(seed=9))
    resumed = learner.run(full, resume=True)
    assert torch.isfinite(resumed.errors).all() and not math.isnan(resumed.evidence.sum().item())
    _assert_same_run(reference, resumed, reference_learner, learner)


def test_a_last_window_cut_short_continues_only_over_the_same_stream(tmp_path) -> None:
    """35 steps in windows of 10 end with a 5-step window: the same stream resumes (nothing to
    do), a longer one is refused (that window cannot be run again as the longer run would)."""
    full, path = _stream(steps=50, seed=8), tmp_path / "run.pt"
    torch.manual_seed(1)
    first = _learner(path).run(full[:, :35])
    again = _learner(path).run(full[:, :35], resume=True)
    assert torch.equal(first.errors, again.errors) and len(again.metrics) == 4
    message = _refusal(path, _learner(path), full)
    assert _differences(message) == [
        "stream steps: saved 35 consumed, ending on a shorter last window (5 of 10 steps), given 50: a "
        "longer stream cannot continue that window as the uninterrupted run would; follow a growing "
        "stream in whole windows"
    ]
