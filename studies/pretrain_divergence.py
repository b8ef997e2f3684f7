"""Which component drives a diverging pre-training, and what keeping the best step gives; seeds alone.

    python studies/pretrain_divergence.py --seeds 0 11 1 -- steps=1000

For each seed, pre-training runs five ways: every component learned (the protocol); each of
dynamics, proposal and measurement left at its initialisation in turn (``pretrain.learn``);
and every component learned with ``pretrain.keep_best``. Each row prints the step of the
lowest pre-training loss, the last loss over the lowest (far above 1: the pre-training
diverged) and the frozen pre-trained filter's pooled RMSE on the online stream. Everything
after ``--`` is a hydra override of ``configs/<--config>.yaml`` (default ``online_tracking``).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from hydra import compose, initialize_config_dir

import oldpf_td.experiments.config_schema  # noqa: F401  (registers the configs' schema before compose)
from oldpf_td.experiments.filters_from_config import COMPONENTS
from oldpf_td.experiments.reporting import last_over_lowest
from oldpf_td.experiments.runner import run_experiment
from oldpf_td.runtime import configure_cpu

CONFIGS = Path(__file__).resolve().parent.parent / "configs"


def _rows() -> dict[str, list[str]]:
    """Row label -> the overrides that make it."""
    rows = {"all learned": []}
    for frozen in COMPONENTS:
        learned = ",".join(c for c in COMPONENTS if c != frozen)
        rows[f"{frozen} frozen"] = [f"pretrain.learn=[{learned}]"]
    rows["all learned, keep_best"] = ["pretrain.keep_best=true"]
    return rows


def main() -> None:
    argv = sys.argv[1:]
    overrides = argv[argv.index("--") + 1 :] if "--" in argv else []
    own = argv[: argv.index("--")] if "--" in argv else argv
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--config", default="online_tracking")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(own)
    configure_cpu(args.threads)
    fixed = ["logger=none", "runtime.progress=false", "methods=[pretrained]", *overrides]
    print(f"torch threads {args.threads}; overrides: {' '.join(overrides) or 'none'}")
    print(f"{'seed':>5} {'pre-training':<32} {'lowest step':>11} {'last / lowest':>13} {'RMSE':>10} {'s':>5}")
    for seed in args.seeds:
        for label, extra in _rows().items():
            started = time.perf_counter()
            with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"):
                cfg = compose(args.config, overrides=[*fixed, f"seed={seed}", *extra])
            result = run_experiment(cfg)["pretrained"]
            losses = result["pretrain_losses"]
            lowest = min(range(len(losses)), key=losses.__getitem__)
            seconds = time.perf_counter() - started
            print(
                f"{seed:>5} {label:<32} {lowest:>11d} {last_over_lowest(losses):>13.1f} "
                f"{result['rmse']:>10.1f} {seconds:>5.0f}",
                flush=True,
            )


if __name__ == "__main__":
    main()
