"""Is the learned transition too sharp to filter with at N = 100? The frozen pre-trained filter,
its dynamics' base noise scaled by a factor k when it filters.

Pre-training fits the dynamics by teacher-forced likelihood, so their noise is the data's own
(nearly deterministic on the tracking task). A bootstrap filter with 100 particles proposes
from it. This study pre-trains the main job's filter once, then filters the online stream with
the base noise of every dynamics noise module multiplied by each ``k`` (the density and the
draws both, the flow unchanged), and prints each k's pooled RMSE per seed, mean ESS and mean
ELBO per window: does the evidence the filter estimates peak where its error is lowest? The
pre-training's own calibration of the widening is off here (``pretrain.calibrate_inflation=false``):
the factors multiply the likelihood fit's noise. ``--online-seeds`` reruns each factor with other
online random draws (the run-to-run spread of a fixed pre-trained filter).

    python studies/filter_inflation.py                                     # the no-shift control
    python studies/filter_inflation.py --setting shift --factors 1 3 10 30 -- filter.dynamics=invariant
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir

import oldpf_td.experiments.config_schema  # noqa: F401  (registers the configs' schema)
from oldpf_td.addons.inflation import dynamics_noises
from oldpf_td.experiments.run_pretraining import pretrained_filter
from oldpf_td.online import LearningOptions, OnlineLearner
from oldpf_td.runtime import configure_cpu

CONFIGS = str(Path(__file__).resolve().parents[1] / "configs")
SETTINGS = {"noshift": ["pretrain.stage=online"], "shift": []}


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--factors", type=float, nargs="+", default=[1, 2, 4, 8, 16, 32, 64])
    parser.add_argument("--setting", choices=list(SETTINGS), default="noshift")
    parser.add_argument("--online-seeds", type=int, nargs="+", default=[1])
    parser.add_argument(
        "overrides", nargs="*", help="hydra overrides (e.g. seed=3, filter.dynamics=invariant)"
    )
    args = parser.parse_args()
    with initialize_config_dir(config_dir=CONFIGS, version_base="1.3"):
        cfg = compose(
            "online_tracking",
            overrides=[
                "logger=none",
                "pretrain.calibrate_inflation=false",
                *SETTINGS[args.setting],
                *args.overrides,
            ],
        )
    configure_cpu(cfg.runtime.threads, cfg.runtime.flush_denormal, cfg.runtime.network_kernels)
    pre = pretrained_filter(cfg)
    pf, data = pre.particle_filter, pre.data
    noises = dynamics_noises(pf)
    print("| k | online seed | pooled RMSE per seed | mean ESS | mean ELBO / window |")
    print("| --- | --- | --- | --- | --- |")
    for factor in args.factors:
        for noise in noises:
            noise.set_inflation(factor)
        for online_seed in args.online_seeds:
            torch.manual_seed(online_seed)
            learner = OnlineLearner(
                pf,
                "pretrained",
                None,
                window_length=cfg.online.window_length,
                options=LearningOptions(ensemble_size=data.ensemble_size),
            )
            run = learner.run(data.stream)
            rmse = ", ".join(f"{v:.1f}" for v in run.errors.nanmean(1).tolist())
            ess = sum(m["ess"] for m in run.metrics) / len(run.metrics)
            elbo = sum(m["log_evidence"] for m in run.metrics) / len(run.metrics)
            print(f"| {factor:g} | {online_seed} | {rmse} | {ess:.1f} | {elbo:.1f} |", flush=True)


if __name__ == "__main__":
    main()
