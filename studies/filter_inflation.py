"""Is the learned transition too sharp to filter with at N = 100? The frozen pre-trained filter,
its dynamics' base noise scaled by a factor k when it filters.

Pre-training fits the dynamics by teacher-forced likelihood, so their noise is the data's own
(nearly deterministic on the tracking task). A bootstrap filter with 100 particles proposes
from it. This study pre-trains the main job's filter once, then filters the online stream with
the base noise of every dynamics noise module multiplied by each ``k`` (the density and the
draws both, the flow unchanged), and prints each k's pooled RMSE per seed, mean ESS and mean
ELBO per window: does the evidence the filter estimates peak where its error is lowest?

    python studies/filter_inflation.py                                     # the no-shift control
    python studies/filter_inflation.py --setting shift --factors 1 3 10 30 -- filter.dynamics=invariant
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir

import oldpf_td.config_schema  # noqa: F401  (registers the configs' schema)
from oldpf_td.modules.noise import DiagonalGaussianNoise
from oldpf_td.online import OnlineLearner
from oldpf_td.pretraining import pretrained_filter
from oldpf_td.runtime import configure_cpu

CONFIGS = str(Path(__file__).resolve().parents[1] / "configs")
SETTINGS = {"noshift": ["pretrain.stage=online"], "shift": []}


def _inflate(noises: list[DiagonalGaussianNoise], starts: list[torch.Tensor], factor: float) -> None:
    """Set each noise's log-scale to its pre-trained one plus ``log(factor)``."""
    with torch.no_grad():
        for noise, raw in zip(noises, starts, strict=True):
            log_scale = noise.lo + (noise.hi - noise.lo) * torch.sigmoid(raw) + math.log(factor)
            noise.raw.copy_(torch.logit((log_scale - noise.lo) / (noise.hi - noise.lo)))


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--factors", type=float, nargs="+", default=[1, 2, 4, 8, 16, 32, 64])
    parser.add_argument("--setting", choices=list(SETTINGS), default="noshift")
    parser.add_argument(
        "overrides", nargs="*", help="hydra overrides (e.g. seed=3, filter.dynamics=invariant)"
    )
    args = parser.parse_args()
    with initialize_config_dir(config_dir=CONFIGS, version_base="1.3"):
        cfg = compose("online_tracking", overrides=["logger=none", *SETTINGS[args.setting], *args.overrides])
    configure_cpu(cfg.threads, cfg.flush_denormal, cfg.network_kernels)
    pre = pretrained_filter(cfg)
    pf, data = pre.particle_filter, pre.data
    noises = [m for n, m in pf.named_modules() if isinstance(m, DiagonalGaussianNoise) and "dynamics" in n]
    starts = [noise.raw.detach().clone() for noise in noises]
    print("| k | pooled RMSE per seed | mean ESS | mean ELBO / window |\n| --- | --- | --- | --- |")
    for factor in args.factors:
        _inflate(noises, starts, factor)
        torch.manual_seed(1)
        learner = OnlineLearner(
            pf, "pretrained", None, window_length=cfg.window_length, ensemble_size=data.ensemble_size
        )
        run = learner.run(data.stream)
        rmse = ", ".join(f"{v:.1f}" for v in run.errors.nanmean(1).tolist())
        ess = sum(m["ess"] for m in run.metrics) / len(run.metrics)
        elbo = sum(m["log_evidence"] for m in run.metrics) / len(run.metrics)
        print(f"| {factor:g} | {rmse} | {ess:.1f} | {elbo:.1f} |", flush=True)


if __name__ == "__main__":
    main()
