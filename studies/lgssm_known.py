"""What online learning does to a linear Gaussian filter that knows the model's form.

    python studies/lgssm_known.py --d 2 --variant paper --seeds 0 1 2 [--learn measurement]
        [--lr 0.05] [--weight-decay 0.01] [--segment 500] [--resampling-gradient marginal]

Builds the ``lgssm<d>_known`` filter of the reproduction (``filter.dynamics=known``,
``filter.measurement=known``: ``A`` and ``C`` learned, the noises fixed, the locally optimal
proposal), pre-trains it as the reproduction does, then runs ``--method`` on the online streams
segment by segment. After each segment it prints, averaged over the seeds: the segment's RMSE;
the exact (Kalman) log-likelihood per step of the first 2,000 online observations under the
learned model and under the true one; and the learned emission against the true one as
``C_true^{-1} C_learned = U P`` (polar decomposition): the scale (mean singular value of ``P``;
1 when right) and the rotation (the largest angle of ``U``, in degrees; 0 when the latent
coordinates are the true ones). Any orthogonal change of the latent coordinates that the
dynamics allow leaves the evidence unchanged and moves the RMSE; this separates the two.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir

import oldpf_td.experiments.config_schema  # noqa: F401  (registers the configs' schema before compose)
from oldpf_td.data.kalman import kalman_filter
from oldpf_td.data.lgssm import lgssm_params
from oldpf_td.experiments.filters_from_config import elbo_options
from oldpf_td.experiments.run_pretraining import pretrained_filter
from oldpf_td.experiments.runner import frozen_components, set_online_hyperparameters
from oldpf_td.online import LearningOptions, OnlineLearner

EVIDENCE_STEPS = 2000


def _config(args: argparse.Namespace):
    overrides = [
        "logger=none",
        f"experiment.d={args.d}",
        f"experiment.variant={args.variant}",
        f"seeds=[{','.join(map(str, args.seeds))}]",
        "filter.dynamics=known",
        "filter.measurement=known",
        f"online.lr={args.lr}",
        f"optimizer.weight_decay={args.weight_decay}",
        f"online.learn=[{','.join(args.learn)}]",
        "runtime.progress=false",
        f"filter.resampling_gradient={args.resampling_gradient}",
    ]
    configs = Path(__file__).resolve().parents[1] / "configs"
    with initialize_config_dir(config_dir=str(configs), version_base=None):
        return compose("online_lgssm", overrides=overrides)


def _member_matrices(linear: torch.nn.Module, d: int) -> torch.Tensor:
    return linear.layer.weight.detach().reshape(-1, d, d).double()


def _rotation_and_scale(true_emission: torch.Tensor, learned: torch.Tensor) -> tuple[float, float]:
    relative = torch.linalg.solve(true_emission, learned)
    u, s, vh = torch.linalg.svd(relative)
    rotation = u @ vh
    angles = torch.linalg.eigvals(rotation).angle().abs()
    return math.degrees(float(angles.max())), float(s.mean())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--d", type=int, default=2)
    parser.add_argument("--variant", default="paper", choices=["paper", "code"])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--method", default="ol_dpf", choices=["ol_dpf", "oracle"])
    parser.add_argument("--learn", nargs="+", default=["dynamics", "proposal", "measurement"])
    parser.add_argument("--lr", type=float, default=0.05, help="online learning rate")
    parser.add_argument("--weight-decay", type=float, default=0.01, help="AdamW's (the published code: 0.01)")
    parser.add_argument(
        "--beta2", type=float, default=None, help="Adam's second-moment decay online (default: kept, 0.999)"
    )
    parser.add_argument(
        "--resampling-gradient", default="values", choices=["values", "stop_gradient", "marginal"]
    )
    parser.add_argument("--segment", type=int, default=500, help="steps between reports")
    parser.add_argument("--steps", type=int, default=5000)
    args = parser.parse_args()
    torch.set_num_threads(1)
    cfg = _config(args)
    cfg.steps = args.steps
    pre = pretrained_filter(cfg)
    pf, optimizer = pre.particle_filter, pre.optimizer
    set_online_hyperparameters(optimizer, cfg.online.lr, args.beta2)
    dynamics = pf.step.module["propose"].dynamics
    measurement = pf.step.module["likelihood"].measurement
    truth = lgssm_params(args.d, "online", args.variant, dtype=torch.float64)
    stream = pre.data.stream
    observations = stream.get("observation").double()[:, :EVIDENCE_STEPS]
    true_evidence = kalman_filter(truth, observations).log_likelihood.mean().item() / EVIDENCE_STEPS
    print(
        f"d={args.d} variant={args.variant} seeds={args.seeds} method={args.method} learn={args.learn} "
        f"lr={args.lr} weight_decay={args.weight_decay} beta2={args.beta2} "
        f"resampling_gradient={args.resampling_gradient}; "
        f"true model's log-likelihood per step {true_evidence:.3f}"
    )
    print("steps | RMSE | learned log-lik/step | C scale | C rotation (deg)")
    torch.manual_seed(args.seeds[0] + 1)
    learner = OnlineLearner(
        pf,
        args.method,
        optimizer,
        window_length=cfg.online.window_length,
        options=LearningOptions(ensemble_size=pre.data.ensemble_size, elbo_options=elbo_options(cfg.filter)),
    )
    particles = None
    with frozen_components(pf, list(cfg.online.learn)):
        for start in range(0, args.steps, args.segment):
            run = learner.run(stream[:, start : start + args.segment], particles=particles)
            particles = run.particles
            emissions = _member_matrices(measurement.mean_map, args.d)
            transitions = _member_matrices(dynamics.mean_map, args.d)
            evidence, rotations, scales = [], [], []
            for k in range(emissions.shape[0]):
                learned = dataclasses.replace(truth, emission=emissions[k], transition=transitions[k])
                evidence.append(kalman_filter(learned, observations[k : k + 1]).log_likelihood.item())
                rotation, scale = _rotation_and_scale(truth.emission, emissions[k])
                rotations.append(rotation)
                scales.append(scale)
            print(
                f"{start + args.segment:5d} | {run.errors.mean().item():.3f} | "
                f"{sum(evidence) / len(evidence) / EVIDENCE_STEPS:.3f} | {sum(scales) / len(scales):.3f} | "
                f"{sum(rotations) / len(rotations):.1f}",
                flush=True,
            )


if __name__ == "__main__":
    main()
