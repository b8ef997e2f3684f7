"""Tracking with the known kinematic form: can the online ELBO learn the turn constant ``a``?

    python benchmarks/tracking_turn.py --seeds 0 1 2 3 4 --steps 5000

The filter is a bootstrap particle filter with the true form of both models
(:class:`~oldpf_td.modules.tracking_models.TrackingDynamics`, process noise inflated
``--inflation`` times, and :class:`~oldpf_td.modules.tracking_models.TrackingMeasurement`);
the only unknown is the turn constant ``a`` (``+5`` in pre-training, ``-5`` online), so the
state's coordinates are pinned and the shift is the paper's real one. For each seed (the
``code`` variant's online stream of ``configs/online_tracking.yaml``) it prints:

1. the landscape: mean ELBO per window and pooled RMSE of the filter frozen at each ``a`` of
   ``--grid``;
2. online learning of ``a`` from each of ``--starts`` (default: the pre-training value ``+5``;
   one Adam step per window at each of ``--lrs``), by the ELBO (``ol_dpf``) and supervised
   (``oracle``);
3. ELBO selection: filters run side by side, and each window's estimate is taken from the one
   whose ELBO, discounted by ``--forget`` per window, was best over the windows before it
   (causal; no ground truth): among the grid's frozen filters, and, with several
   ``--starts``, among the ``ol_dpf`` runs of each learning rate (multi-start learning).
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir

from oldpf_td.data.tracking import tracking_params
from oldpf_td.experiments import make_data
from oldpf_td.modules.filter import build_filter
from oldpf_td.modules.tracking_models import TrackingDynamics, TrackingMeasurement, tracking_prior
from oldpf_td.training import OnlineLearner, OnlineResult

CONFIGS = Path(__file__).resolve().parent.parent / "configs"


def _data(seed: int, steps: int):
    with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"):
        cfg = compose("online_tracking", overrides=["logger=none"])
    return make_data(cfg.experiment, seed, steps, cfg.pretrain.trajectories, cfg.pretrain.length)


def _filter(a: float, learn: bool, prior, args):
    params = dataclasses.replace(tracking_params("pretrain"), a=a)
    dynamics = TrackingDynamics(params, args.inflation, learn_turn=learn)
    measurement = TrackingMeasurement(tracking_params("pretrain"))
    pf = build_filter(dynamics=dynamics, measurement=measurement, prior=prior, num_particles=args.particles)
    return pf, dynamics


def _run(data, a: float, method: str, lr: float, seed: int, args) -> tuple[OnlineResult, float]:
    torch.manual_seed(seed + 1)
    pf, dynamics = _filter(a, method != "pretrained", tracking_prior(data.pretrain.get("state")), args)
    optimizer = None if method == "pretrained" else torch.optim.Adam(dynamics.parameters(), lr=lr)
    result = OnlineLearner(pf, method, optimizer, window_length=args.window).run(data.stream)
    final_a = dynamics.a.item() if dynamics.learn_turn else a
    return result, final_a


def _summary(result: OnlineResult) -> tuple[float, float, float]:
    errors = result.errors[0]
    quarter = errors.shape[0] // 4
    evidence = torch.tensor([m["log_evidence"] for m in result.metrics])
    return errors.mean().item(), errors[-quarter:].mean().item(), evidence.mean().item()


def elbo_selected_errors(
    runs: list[OnlineResult], window: int, forget: float
) -> tuple[torch.Tensor, list[int]]:
    """Per-step errors of the causal ELBO selection among ``runs`` (one stream each), and the choices.

    Window ``k`` takes the estimate of the run with the best discounted ELBO over windows ``< k``
    (``sum_j forget**(k - 1 - j) elbo_j``); window 0 takes run 0.
    """
    evidence = torch.tensor([[m["log_evidence"] for m in run.metrics] for run in runs])  # (R, K)
    errors = torch.stack([run.errors[0] for run in runs])  # (R, T)
    score = torch.zeros(len(runs))
    chosen, selected = [], torch.empty_like(errors[0])
    for k in range(evidence.shape[1]):
        pick = int(score.argmax()) if k else 0
        chosen.append(pick)
        selected[k * window : (k + 1) * window] = errors[pick, k * window : (k + 1) * window]
        score = forget * score + evidence[:, k]
    return selected, chosen


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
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
        f"tracking (code), known form, bootstrap, N = {args.particles}, process noise x{args.inflation}, "
        f"{args.steps} steps, window {args.window}, torch threads {args.threads}"
    )
    print("seed | filter | a at the end | pooled RMSE | last-quarter RMSE | ELBO / window | wall s")
    for seed in args.seeds:
        data = _data(seed, args.steps)
        frozen = []
        for a in args.grid:
            start = time.perf_counter()
            result, _ = _run(data, a, "pretrained", 0.0, seed, args)
            frozen.append(result)
            print(f"{seed} | frozen | {a:+.2f} | " + _row(result, start))
        learned: dict[float, list[OnlineResult]] = {lr: [] for lr in args.lrs}
        for method in ("ol_dpf", "oracle"):
            for lr in args.lrs:
                for a0 in args.starts:
                    start = time.perf_counter()
                    result, final_a = _run(data, a0, method, lr, seed, args)
                    if method == "ol_dpf":
                        learned[lr].append(result)
                    label = f"{method}, lr {lr:g}, from {a0:+g}"
                    print(f"{seed} | {label} | {final_a:+.2f} | " + _row(result, start))
        _print_selection(seed, "the grid's frozen filters", frozen, args)
        if len(args.starts) > 1:
            for lr, runs in learned.items():
                _print_selection(seed, f"the ol_dpf runs, lr {lr:g}", runs, args)


def _print_selection(seed: int, among: str, runs: list[OnlineResult], args) -> None:
    errors, chosen = elbo_selected_errors(runs, args.window, args.forget)
    quarter = errors.shape[0] // 4
    counts = torch.bincount(torch.tensor(chosen), minlength=len(runs))
    print(
        f"{seed} | ELBO-selected among {among} (forget {args.forget:g}) | windows per run "
        f"{counts.tolist()} | {errors.mean().item():.1f} | {errors[-quarter:].mean().item():.1f} | |"
    )


def _row(result: OnlineResult, start: float) -> str:
    pooled, last, elbo = _summary(result)
    return f"{pooled:.1f} | {last:.1f} | {elbo:.2f} | {time.perf_counter() - start:.0f}"


if __name__ == "__main__":
    main()
