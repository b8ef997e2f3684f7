"""Tracking seeds run one at a time against the same seeds as members of one ensemble.

    python studies/tracking_seeds.py --seeds 0 1 2 3 4 5 6 7 8 9 10 11 -- methods=[pretrained] steps=1000

Everything after ``--`` is a hydra override of ``configs/online_tracking.yaml``. For each method
it prints each seed's pooled RMSE stand-alone and as an ensemble member, and how many seeds of
each lost the target (pooled RMSE above ``--lost-above``). A member differs from its stand-alone
run only in the shared preprocessing and the random draws (``docs/many-streams.md``), so the two
columns should agree in distribution, not seed by seed.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir

import oldpf_td.experiments.config_schema  # noqa: F401  (registers the configs' schema before compose)
from oldpf_td.experiments.runner import run_experiment

CONFIGS = Path(__file__).resolve().parent.parent / "configs"


def _config(overrides: list[str]):
    with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"):
        return compose("online_tracking", overrides=["logger=none", "runtime.progress=false", *overrides])


def main() -> None:
    argv = sys.argv[1:]
    overrides = argv[argv.index("--") + 1 :] if "--" in argv else []
    own = argv[: argv.index("--")] if "--" in argv else argv
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=list(range(8)))
    parser.add_argument("--lost-above", type=float, default=3000.0, help="pooled RMSE of a lost seed")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(own)
    torch.set_num_threads(args.threads)
    seeds = ",".join(str(s) for s in args.seeds)
    ensemble = run_experiment(_config([*overrides, f"seeds=[{seeds}]"]))
    alone = {s: run_experiment(_config([*overrides, f"seed={s}"])) for s in args.seeds}
    for method, result in ensemble.items():
        members = result["errors"].mean(1).tolist()
        singles = [alone[s][method]["errors"].mean().item() for s in args.seeds]
        print(f"\n{method}: pooled RMSE per seed (torch threads {args.threads})")
        print(f"{'seed':>6} {'alone':>10} {'member':>10}")
        for seed, single, member in zip(args.seeds, singles, members, strict=True):
            print(f"{seed:>6} {single:>10.1f} {member:>10.1f}")
        lost_alone = sum(v > args.lost_above for v in singles)
        lost_member = sum(v > args.lost_above for v in members)
        median = torch.tensor(singles).median().item(), torch.tensor(members).median().item()
        print(f"{'median':>6} {median[0]:>10.1f} {median[1]:>10.1f}")
        print(f"{'lost':>6} {lost_alone:>10d} {lost_member:>10d}   (pooled RMSE > {args.lost_above:g})")


if __name__ == "__main__":
    main()
