"""Can the main job's dynamics learn the online circle from one stream's own labels?

Pre-trains the main job's filter (seed and overrides as given), then fits its dynamics by the
pre-training objective (teacher-forced likelihood) to the online stream's true states, cut
into chunks, and filters the whole stream with the fitted filter frozen. It prints the fit's
loss and the RMSE over each block of 1,000 steps. ``--start fresh`` fits freshly initialised
dynamics (the pre-trained sensor kept) instead of the pre-trained ones.

    python studies/stream_fit.py                                   # first 1,000 steps, pre-trained start
    python studies/stream_fit.py --fit-on 5000
    python studies/stream_fit.py --start fresh
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir

from oldpf_td.experiments.config_schema import refuse_moved_overrides
from oldpf_td.experiments.filters_from_config import frozen_components, make_filter
from oldpf_td.experiments.run_pretraining import pretrained_filter
from oldpf_td.offline import pretrain
from oldpf_td.online import OnlineLearner
from oldpf_td.optim import make_optimizer
from oldpf_td.runtime import configure_cpu

CONFIGS = str(Path(__file__).resolve().parents[1] / "configs")


def _blocks(pf, stream, window: int) -> str:
    torch.manual_seed(1)
    errors = OnlineLearner(pf, "pretrained", None, window_length=window).run(stream).errors[0]
    blocks = [f"{errors[i : i + 1000].mean().item():.0f}" for i in range(0, errors.shape[0], 1000)]
    return f"pooled {errors.mean().item():.1f}, per 1,000 steps {' / '.join(blocks)}"


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--fit-on", type=int, default=1000, help="the first steps whose labels are fitted")
    parser.add_argument("--chunk", type=int, default=50, help="steps a training chunk")
    parser.add_argument("--fit-steps", type=int, default=900, help="optimiser steps of the fit")
    parser.add_argument("--start", choices=["pretrained", "fresh"], default="pretrained")
    parser.add_argument("overrides", nargs="*", help="hydra overrides of the main job")
    args = parser.parse_args()
    refuse_moved_overrides(args.overrides)
    with initialize_config_dir(config_dir=CONFIGS, version_base="1.3"):
        cfg = compose("online_tracking", overrides=["logger=none", *args.overrides])
    configure_cpu(cfg.runtime.threads, cfg.runtime.flush_denormal, cfg.runtime.network_kernels)
    pre = pretrained_filter(cfg)
    pf, stream = pre.particle_filter, pre.data.stream
    print(f"pre-trained, frozen: {_blocks(pf, stream, cfg.online.window_length)}")
    optimizer = pre.optimizer
    if args.start == "fresh":
        fresh = make_filter(pre.data, cfg.filter, cfg.num_particles).state_dict()
        pf.load_state_dict(
            {k: fresh[k] if ".dynamics." in f".{k}" else v for k, v in pf.state_dict().items()}
        )
        optimizer = make_optimizer(pf.parameters(), **dict(cfg.optimizer))
    chunks = args.fit_on // args.chunk
    trajectories = stream[0, : chunks * args.chunk].reshape(chunks, args.chunk)
    with frozen_components(pf, ["dynamics"]):
        losses = pretrain(
            pf,
            trajectories,
            optimizer,
            epochs=max(1, args.fit_steps * 10 // chunks),
            batch_size=min(10, chunks),
            objective="likelihood",
            generator=torch.Generator().manual_seed(0),
        )
    print(
        f"fitted ({args.start} start) on the first {args.fit_on} labelled steps, {len(losses)} steps: "
        f"loss {losses[0]:.1f} -> {losses[-1]:.1f}; frozen: {_blocks(pf, stream, cfg.online.window_length)}"
    )


if __name__ == "__main__":
    main()
