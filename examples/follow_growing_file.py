"""Follow a recording that grows: learn online from each new whole window, checkpointing as it goes.

    python examples/follow_growing_file.py --demo        # simulates a growing recording, then exits
    python examples/follow_growing_file.py --stream live.pt --checkpoint run.pt --poll 5

Each poll loads the recording (``load_stream``: ``.pt``, ``.npy`` or ``.csv``), keeps its whole
windows, and calls ``learner.run(stream, resume=True)``: the run continues at the first window the
checkpoint has not seen, and ends as a run over the longer stream from the start would. A process
restarted later picks up from the checkpoint the same way. The checkpoint is refused, with each
difference named, if the recording's first steps are not those it has seen, or the set-up differs.

Whoever writes the recording must replace it whole (``save_stream`` writes a temporary file and
renames it), or a poll may read half of it. The filter here is a small NF-DPF on the linear
Gaussian task (d = 2), pre-trained for a few steps on simulated trajectories; put your own in
``build_learner``. ``--demo`` writes the recording itself (``--grow`` steps a poll, up to
``--steps``), then checks the followed run against one uninterrupted run over the final recording.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import torch
from omegaconf import OmegaConf
from tensordict import TensorDictBase

from oldpf_td.checkpoints import read_checkpoint
from oldpf_td.data.lgssm import lgssm_params, simulate_lgssm
from oldpf_td.data.windows import load_stream, save_stream
from oldpf_td.experiments.filters_from_config import make_filter
from oldpf_td.experiments.registry import make_data
from oldpf_td.offline import pretrain
from oldpf_td.online import OnlineLearner, OnlineResult, Recording
from oldpf_td.optim import make_optimizer

FILTER_CONFIG = Path(__file__).resolve().parents[1] / "configs" / "filter" / "nf.yaml"


def build_learner(args: argparse.Namespace, checkpoint: Path | None) -> OnlineLearner:
    """The same pre-trained filter and optimiser on every start (seeded); then the RNG of the run."""
    torch.manual_seed(args.seed)
    data = make_data(SimpleNamespace(name="lgssm", d=2, variant="code"), args.seed, args.window, 20, 20)
    particle_filter = make_filter(data, OmegaConf.load(FILTER_CONFIG), args.particles)
    optimizer = make_optimizer(particle_filter.parameters(), "adam", lr=0.005)
    pretrain(particle_filter, data.pretrain, optimizer, epochs=1, batch_size=10)
    torch.manual_seed(args.seed + 1)  # a resumed run takes its RNG state from the checkpoint instead
    return OnlineLearner(
        particle_filter,
        "ol_dpf",
        optimizer,
        window_length=args.window,
        records=Recording(checkpoint_path=checkpoint, checkpoint_every=args.checkpoint_every),
    )


def whole_windows(stream: TensorDictBase, window: int) -> TensorDictBase | None:
    """The stream's whole windows (``None`` before the first): a checkpoint that ends on a
    shorter last window cannot be continued over a longer stream."""
    steps = stream.batch_size[1] // window * window
    return stream[:, :steps] if steps else None


def follow_once(learner: OnlineLearner, path: Path, done: int) -> tuple[int, OnlineResult | None]:
    """Load the recording and learn from its new whole windows; the windows done, and the result."""
    stream = whole_windows(load_stream(path, obs_dim=2), learner.window_length)
    if stream is None:
        return done, None
    result = learner.run(stream, resume=True)
    windows = len(result.metrics)
    if windows > done:
        new = result.metrics[done:]
        rmse = sum(m["rmse"] for m in new) / len(new) if "rmse" in new[0] else float("nan")
        print(f"{path.name}: windows {done}-{windows - 1} learned (mean window RMSE {rmse:.3f})", flush=True)
    return windows, result


def follow(args: argparse.Namespace, learner: OnlineLearner, path: Path) -> OnlineResult | None:
    """Poll ``path`` until it has not grown for ``--idle-polls`` polls (forever when 0)."""
    checkpoint = learner.checkpoint_path
    done = read_checkpoint(checkpoint)["windows_done"] if checkpoint and checkpoint.exists() else 0
    idle, last, result = 0, None, None
    while not args.idle_polls or idle < args.idle_polls:
        stamp = path.stat().st_mtime_ns if path.exists() else None
        if stamp is not None and stamp != last:
            done, result = follow_once(learner, path, done)
            last, idle = stamp, 0
        else:
            idle += 1
        time.sleep(args.poll)
    return result


def demo(args: argparse.Namespace) -> None:
    """Grow a recording poll by poll, follow it, and compare with one uninterrupted run."""
    folder = Path(tempfile.mkdtemp(prefix="follow_growing_file_"))
    path, checkpoint = folder / "live.pt", folder / "run.pt"
    online = lgssm_params(2, "online", "code")
    full = simulate_lgssm(online, 1, args.steps, generator=torch.Generator().manual_seed(args.seed + 2))
    learner = build_learner(args, checkpoint)
    done, result = 0, None
    for steps in range(args.grow, args.steps + args.grow, args.grow):
        save_stream(full[:, : min(steps, args.steps)], path)  # the recorder: the file, replaced whole
        done, result = follow_once(learner, path, done)
    assert result is not None, "--steps is shorter than one window"
    reference_learner = build_learner(args, None)
    reference = reference_learner.run(whole_windows(full, args.window))
    same = torch.equal(result.errors, reference.errors) and torch.equal(result.evidence, reference.evidence)
    print(f"followed run over {result.errors.shape[1]} steps equals one uninterrupted run: {same}")
    print(f"recording and checkpoint in {folder}")
    if not same:
        raise SystemExit(1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--demo", action="store_true", help="simulate the growing recording, then exit")
    parser.add_argument("--stream", type=Path, help="the recording to follow (.pt, .npy or .csv)")
    parser.add_argument("--checkpoint", type=Path, help="the checkpoint file (written, and resumed from)")
    parser.add_argument("--poll", type=float, default=5.0, help="seconds between polls")
    parser.add_argument("--idle-polls", type=int, default=0, help="exit after this many polls without growth")
    parser.add_argument("--steps", type=int, default=200, help="--demo: the recording's final length")
    parser.add_argument("--grow", type=int, default=45, help="--demo: steps the recording grows a poll")
    parser.add_argument("--window", type=int, default=10)
    parser.add_argument("--particles", type=int, default=50)
    parser.add_argument("--checkpoint-every", type=int, default=5, help="windows between checkpoints")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)
    if args.demo:
        demo(args)
        return
    if args.stream is None or args.checkpoint is None:
        parser.error("give --stream and --checkpoint (or --demo)")
    follow(args, build_learner(args, args.checkpoint), args.stream)


if __name__ == "__main__":
    main()
