"""Tracking with the known kinematic form: can the online ELBO learn the turn constant ``a``?

    python studies/tracking_turn.py --seeds 0 1 2 3 4 --steps 5000

The filter is a bootstrap particle filter with the true form of both models
(:class:`~oldpf_td.experiments.tasks.tracking.models.TrackingDynamics`, process noise inflated
``--inflation`` times, and :class:`~oldpf_td.experiments.tasks.tracking.models.TrackingMeasurement`);
the only unknown is the turn constant ``a`` (``+5`` in pre-training, ``-5`` online), so the
state's coordinates are pinned and the shift is the paper's real one. For each seed (the
``--variant``'s online stream of ``configs/online_tracking.yaml``) it prints:

1. the landscape: mean ELBO per window and pooled RMSE of the filter frozen at each ``a`` of
   ``--grid``;
2. online learning of ``a`` from each of ``--starts`` (default: the pre-training value ``+5``;
   one Adam step per window at each of ``--lrs``), by the ELBO (``ol_dpf``) and supervised
   (``oracle``);
3. ELBO selection (:func:`~oldpf_td.addons.selection.select_by_evidence`): each window's estimate is
   taken from the filter whose ELBO, discounted by ``--forget`` per window, was best over the
   windows before it (causal; no ground truth): among the grid's frozen filters, and, with
   several ``--starts``, among the ``ol_dpf`` runs of each learning rate (multi-start learning).

The grid's filters, and the starts of each method and learning rate, run as the members of one
ensemble, in one vectorised pass over copies of the stream.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir

import oldpf_td.experiments.config_schema  # noqa: F401  (registers the configs' schema before compose)
from oldpf_td.addons.multistart import replicate_streams
from oldpf_td.addons.selection import select_by_evidence
from oldpf_td.experiments.filters_from_config import make_filter
from oldpf_td.experiments.registry import make_data
from oldpf_td.online import LearningOptions, OnlineLearner, OnlineResult

CONFIGS = Path(__file__).resolve().parent.parent / "configs"


def _setup(seed: int, args):
    """The seed's data and the filter config: both models' true forms, only ``a`` learned."""
    overrides = [
        "logger=none",
        f"experiment.variant={args.variant}",
        "filter.measurement=known",
        "filter.dynamics=known",
        f"filter.noise_inflation={args.inflation}",
    ]
    with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"):
        cfg = compose("online_tracking", overrides=overrides)
    data = make_data(cfg.experiment, seed, args.steps, cfg.pretrain.trajectories, cfg.pretrain.length)
    return data, cfg.filter


def _run(
    data, filter_cfg, starts: list[float], method: str, lr: float, seed: int, args
) -> tuple[OnlineResult, list[float]]:
    """One vectorised pass: every start filters (and learns on) its own copy of the stream."""
    torch.manual_seed(seed + 1)
    members = dataclasses.replace(data, num_seeds=len(starts))  # one member per start
    pf = make_filter(members, filter_cfg, args.particles)
    dynamics = pf.step.module["propose"].dynamics
    with torch.no_grad():
        dynamics.a.copy_(torch.tensor(starts).reshape(dynamics.a.shape))
    optimizer = None if method == "pretrained" else torch.optim.Adam(dynamics.parameters(), lr=lr)
    learner = OnlineLearner(
        pf, method, optimizer, window_length=args.window, options=LearningOptions(ensemble_size=len(starts))
    )
    result = learner.run(replicate_streams(data.stream, len(starts)))
    return result, dynamics.a.detach().reshape(-1).tolist()


def _summary(errors: torch.Tensor, evidence: torch.Tensor) -> str:
    quarter = errors.shape[0] // 4
    return (
        f"{errors.mean().item():.1f} | {errors[-quarter:].mean().item():.1f} | {evidence.mean().item():.2f}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--variant", choices=["code", "paper"], default="code")
    parser.add_argument("--steps", type=int, default=5000)
    parser.add_argument("--particles", type=int, default=100)
    parser.add_argument("--inflation", type=float, default=100.0)
    parser.add_argument("--window", type=int, default=10)
    parser.add_argument("--grid", type=float, nargs="+", default=[5.0, 2.5, 0.0, -2.5, -5.0, -7.5])
    parser.add_argument("--lrs", type=float, nargs="+", default=[0.005, 0.05])
    parser.add_argument("--starts", type=float, nargs="+", default=[5.0])
    parser.add_argument("--forget", type=float, default=0.9)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(
        f"tracking ({args.variant}), known form, bootstrap, N = {args.particles}, "
        f"process noise x{args.inflation}, {args.steps} steps, window {args.window}, "
        f"torch threads {args.threads}"
    )
    print("seed | filter | a at the end | pooled RMSE | last-quarter RMSE | ELBO / window")
    for seed in args.seeds:
        data, filter_cfg = _setup(seed, args)
        tic = time.perf_counter()
        frozen, _ = _run(data, filter_cfg, args.grid, "pretrained", 0.0, seed, args)
        for row, a in enumerate(args.grid):
            print(f"{seed} | frozen | {a:+.2f} | " + _summary(frozen.errors[row], frozen.evidence[row]))
        _print_selection(seed, "the grid's frozen filters", frozen, args.grid, args)
        print(f"{seed} | ({len(args.grid)} frozen filters in one pass: {time.perf_counter() - tic:.0f} s)")
        for method in ("ol_dpf", "oracle"):
            for lr in args.lrs:
                result, final = _run(data, filter_cfg, args.starts, method, lr, seed, args)
                for row, a0 in enumerate(args.starts):
                    label = f"{method}, lr {lr:g}, from {a0:+g}"
                    summary = _summary(result.errors[row], result.evidence[row])
                    print(f"{seed} | {label} | {final[row]:+.2f} | {summary}")
                if method == "ol_dpf" and len(args.starts) > 1:
                    _print_selection(seed, f"the ol_dpf runs, lr {lr:g}", result, args.starts, args)


def _print_selection(seed: int, among: str, result: OnlineResult, values: list[float], args) -> None:
    selection = select_by_evidence(result.evidence, result.errors, args.window, len(values), args.forget)
    counts = torch.bincount(selection.choices[0], minlength=len(values)).tolist()
    share = ", ".join(f"{a:+g}: {n}" for a, n in zip(values, counts, strict=True))
    errors = selection.errors[0]
    quarter = errors.shape[0] // 4
    print(
        f"{seed} | ELBO-selected among {among} (forget {args.forget:g}; windows per start {share}) | | "
        f"{errors.mean().item():.1f} | {errors[-quarter:].mean().item():.1f} |"
    )


if __name__ == "__main__":
    main()
