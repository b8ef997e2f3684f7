"""What does plain online learning do to the dynamics' noise, and to the ESS?

Pre-trains the main job's filter (the widening's calibration off, as the report's figures were
measured), runs ``ol_dpf`` over the stream without the gate, and prints the dynamics' base
noise scales before and after, the error and the ESS per block of 1,000 steps. ``--freeze-noise``
keeps the noise scales fixed, so that only the mean and the flow learn.

    python studies/online_noise.py                      # the no-shift control, seed 0
    python studies/online_noise.py --freeze-noise
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir

from oldpf_td.addons.inflation import dynamics_noises
from oldpf_td.experiments.config_schema import refuse_moved_overrides
from oldpf_td.experiments.filters_from_config import elbo_options, frozen_components
from oldpf_td.experiments.run_pretraining import pretrained_filter
from oldpf_td.experiments.runner import set_online_hyperparameters
from oldpf_td.online import LearningOptions, OnlineLearner
from oldpf_td.runtime import configure_cpu

CONFIGS = str(Path(__file__).resolve().parents[1] / "configs")


def _scales(noises) -> str:
    return "; ".join(", ".join(f"{v:.4g}" for v in n.member_log_scale().exp()[0].tolist()) for n in noises)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--freeze-noise", action="store_true")
    parser.add_argument("overrides", nargs="*", help="hydra overrides (default: the no-shift control)")
    args = parser.parse_args()
    refuse_moved_overrides(args.overrides)
    overrides = [
        "logger=none",
        "pretrain.calibrate_inflation=false",
        "pretrain.stage=online",
        *args.overrides,
    ]
    with initialize_config_dir(config_dir=CONFIGS, version_base="1.3"):
        cfg = compose("online_tracking", overrides=overrides)
    configure_cpu(cfg.runtime.threads, cfg.runtime.flush_denormal, cfg.runtime.network_kernels)
    pre = pretrained_filter(cfg)
    pf, optimizer = pre.particle_filter, pre.optimizer
    noises = dynamics_noises(pf)
    print(f"dynamics base noise before: {_scales(noises)}")
    set_online_hyperparameters(optimizer, cfg.online.lr, cfg.online.beta2)
    torch.manual_seed(1)
    learner = OnlineLearner(
        pf,
        "ol_dpf",
        optimizer,
        window_length=cfg.online.window_length,
        options=LearningOptions(elbo_options=elbo_options(cfg.filter)),
    )
    with frozen_components(pf, list(cfg.online.learn)):
        for noise in noises if args.freeze_noise else []:
            noise.raw.requires_grad_(False)
        run = learner.run(pre.data.stream)
    errors, ess = run.errors[0], [m["ess"] for m in run.metrics]
    windows = 1000 // cfg.online.window_length
    blocks = [f"{errors[i : i + 1000].mean().item():.0f}" for i in range(0, errors.shape[0], 1000)]
    ess_blocks = [
        f"{sum(ess[i : i + windows]) / len(ess[i : i + windows]):.1f}" for i in range(0, len(ess), windows)
    ]
    print(
        f"ol_dpf: pooled {errors.mean().item():.1f}; per 1,000 steps {' / '.join(blocks)}; "
        f"ESS {' / '.join(ess_blocks)}"
    )
    print(f"dynamics base noise after: {_scales(noises)}")


if __name__ == "__main__":
    main()
