"""Where the bootstrap NF-DPF's online ELBO learning runs away from the state (``paper`` LGSSM).

    python studies/bootstrap_divergence.py            # d = 2, 50 seeds: about 12 minutes on one core
    python studies/bootstrap_divergence.py --d 10 --chunk 500
    python studies/bootstrap_divergence.py --drift-steps 200 filter.dynamics_linear_init=zero

Runs the ``lgssm<d>`` setting of the reproduction's bootstrap table (``variant=paper
filter.proposal=bootstrap "online.learn=[measurement]" online_beta2=0.9``) for ``--num-seeds``
seeds in one vectorised pass, exactly as ``benchmarks/reproduce.py`` does (same pre-training,
seeds and random streams; the members' initial parameters depend on the number of seeds, so
use 50 to match the table). The frozen filter and ``ol_dpf`` then run the online stream in
chunks of ``--chunk`` steps, and after each chunk it records per seed: the chunk's RMSE, the
mean ELBO per window, and the particles' reach, the largest absolute coordinate of the cloud in
the dynamics network's normalised units (its learned mean is soft-bounded at
``oldpf_td.modules.nfdpf.MEAN_BOUND``), beside the true states' reach over the chunk.

It prints each seed's figures over the last 1,000 steps, sorted by ``ol_dpf``'s RMSE, the true
model's exact evidence per window (Kalman) for scale, and a summary: the seeds where ``ol_dpf``
ends worse than the frozen filter, their ELBO against the others', and the correlations of the
RMSE with the reach and with the ELBO.

With ``--drift-steps K`` it then asks what holds a far cloud out: it moves each seed's final
``ol_dpf`` cloud ``K`` steps by the frozen dynamics alone (no observation, no resampling) and by
the true online dynamics ``x_t = A x_{t-1} + N(0, Q)``, and prints the mean particle's distance
from the origin (normalised units) after 1, 10 and ``K`` steps, and the same for a cloud started
at the origin of the normalised coordinates, beside the spectral radius of the linear part of
the dynamics' mean network (which rules far out, where its tanh units saturate). A cloud that the frozen
dynamics carry back in a few steps, as the true ones do, is held out by the measurement's
weights; one they keep out sits at a spurious equilibrium of the pre-trained network, outside
the states it was trained on.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir
from tensordict import TensorDictBase

import oldpf_td.experiments.config_schema  # noqa: F401  (registers the configs' schema before compose)
from oldpf_td.data.kalman import kalman_filter
from oldpf_td.data.lgssm import lgssm_params
from oldpf_td.experiments.filters_from_config import elbo_options, learned_components
from oldpf_td.experiments.reproduction import setting_config
from oldpf_td.experiments.run_pretraining import Pretrained, pretrained_filter
from oldpf_td.experiments.runner import frozen_components, set_online_hyperparameters
from oldpf_td.modules.nfdpf import MEAN_BOUND
from oldpf_td.online import LearningOptions, OnlineLearner

TAIL = 1000


def _config(args: argparse.Namespace):
    overrides = [
        "variant=paper",
        "filter.proposal=bootstrap",
        "online.learn=[measurement]",
        "online.beta2=0.9",
        f"num_seeds={args.num_seeds}",
        f"steps={args.steps}",
        *args.overrides,
    ]
    configs = Path(__file__).resolve().parents[1] / "configs"
    with initialize_config_dir(config_dir=str(configs), version_base=None):
        base = compose("reproduce", overrides=overrides)
    return setting_config(base, f"lgssm{args.d}")


def _reach(values: torch.Tensor, normaliser: torch.nn.Module) -> torch.Tensor:
    """Largest absolute normalised coordinate per stream: ``(B, ..., d) -> (B,)``."""
    return normaliser(values).abs().flatten(1).amax(1)


def run_chunks(cfg, pre: Pretrained, method: str, chunk: int) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    """Run ``method`` from the pre-trained state chunk by chunk.

    Returns per-seed records ``(B, chunks)`` and the final particles ``(B, N, d)``.
    """
    pf, optimizer = pre.particle_filter, pre.optimizer
    learner = OnlineLearner(
        pf,
        method,
        None if method == "pretrained" else optimizer,
        window_length=cfg.online.window_length,
        options=LearningOptions(ensemble_size=len(cfg.seeds), elbo_options=elbo_options(cfg.filter)),
    )
    normaliser = pf.step.module["propose"].dynamics.mean_map.normaliser
    stream = pre.data.stream
    torch.manual_seed(cfg.seeds[0] + 1)  # as run_experiment seeds every method
    particles: TensorDictBase | None = None
    records: dict[str, list[torch.Tensor]] = {"rmse": [], "elbo": [], "reach": [], "true_reach": []}
    with frozen_components(pf, learned_components(cfg, method)):
        for start in range(0, stream.batch_size[1], chunk):
            part = stream[:, start : start + chunk]
            result = learner.run(part, particles)
            particles = result.particles
            records["rmse"].append(result.errors.mean(1))
            records["elbo"].append(result.evidence.nanmean(1))
            records["reach"].append(_reach(particles.get("x"), normaliser))
            records["true_reach"].append(_reach(part.get("state"), normaliser))
    return {key: torch.stack(values, 1) for key, values in records.items()}, particles.get("x")


def _tail(records: dict[str, torch.Tensor], chunk: int) -> dict[str, torch.Tensor]:
    chunks = max(1, TAIL // chunk)
    return {key: values[:, -chunks:].mean(1) for key, values in records.items()}


def _exact_window_evidence(cfg, pre: Pretrained) -> float:
    params = lgssm_params(cfg.experiment.d, "online", cfg.variant, dtype=torch.float64)
    increments = kalman_filter(params, pre.data.stream.get("observation").double()).log_likelihood_increments
    return increments[:, -TAIL:].mean().item() * cfg.online.window_length


@torch.no_grad()
def drift(x: torch.Tensor, move, normaliser: torch.nn.Module, steps: int) -> list[torch.Tensor]:
    """Mean particle's normalised distance from the origin per stream, after each of ``steps`` moves."""
    distances = []
    for _ in range(steps):
        x = move(x)
        distances.append(normaliser(x).mean(-2).norm(dim=-1))
    return distances


def _true_move(cfg):
    """One step of the true online dynamics ``x A^T + N(0, Q)``, drawn as the documented figures were."""
    params = lgssm_params(cfg.experiment.d, "online", cfg.variant)
    noise = torch.linalg.cholesky(params.transition_cov)
    return lambda x: x @ params.transition.T + torch.randn_like(x) @ noise.T


def _report_drift(cfg, pre: Pretrained, final: torch.Tensor, seeds: list[int], steps: int) -> None:
    dynamics = pre.particle_filter.step.module["propose"].dynamics
    normaliser = dynamics.mean_map.normaliser
    start = normaliser(final).mean(-2).norm(dim=-1)
    origin = normaliser.shift.expand_as(final)
    frozen = drift(final, dynamics.sample, normaliser, steps)
    from_origin = drift(origin, dynamics.sample, normaliser, steps)
    true = drift(final, _true_move(cfg), normaliser, steps)
    linear = dynamics.mean_map.inner.linear.layer.weight.detach()
    radius = torch.linalg.eigvals(linear).abs().amax(-1)
    pretrain = torch.linalg.eigvals(lgssm_params(cfg.experiment.d, "pretrain", cfg.variant).transition)
    marks = sorted({0, min(9, steps - 1), steps - 1})
    header = " ".join(f"{'step ' + str(k + 1):>8}" for k in marks)
    print(
        f"drift by the dynamics alone: the mean particle's normalised distance from 0 after each step; "
        f"true dynamics from the final cloud: {torch.stack(true)[-1].max():.2f} or less after {steps} steps"
    )
    print(
        f"linear part of the dynamics' mean network (normalised units): spectral radius "
        f"(the pre-training model's A: {pretrain.abs().max():.2f})"
    )
    print(f"{'seed':>4} {'start':>6} | frozen, from the final cloud: {header} | from 0: {header} | radius")
    for i in start.argsort().tolist():
        row = " ".join(f"{frozen[k][i]:>8.2f}" for k in marks)
        ref = " ".join(f"{from_origin[k][i]:>8.2f}" for k in marks)
        print(f"{seeds[i]:>4} {start[i]:>6.2f} | {'':>29} {row} | {'':>7} {ref} | {radius[i]:>6.2f}")


def _report(frozen: dict[str, torch.Tensor], learned: dict[str, torch.Tensor], seeds: list[int]) -> None:
    print(
        f"{'seed':>4} | {'frozen RMSE':>11} {'ELBO/win':>9} {'reach':>6} | "
        f"{'ol_dpf RMSE':>11} {'ELBO/win':>9} {'reach':>6} | true reach"
    )

    def cells(records: dict[str, torch.Tensor], i: int) -> str:
        return f"{records['rmse'][i]:>11.2f} {records['elbo'][i]:>9.2f} {records['reach'][i]:>6.1f}"

    for i in learned["rmse"].argsort().tolist():
        print(f"{seeds[i]:>4} | {cells(frozen, i)} | {cells(learned, i)} | {learned['true_reach'][i]:.1f}")
    worse = learned["rmse"] > frozen["rmse"]
    print(f"ol_dpf worse than frozen over the last {TAIL} steps: {int(worse.sum())} of {len(seeds)} seeds")
    if worse.any() and not worse.all():
        print(
            f"  their mean ELBO/window {learned['elbo'][worse].mean():.2f}, reach "
            f"{learned['reach'][worse].mean():.1f}; the others' {learned['elbo'][~worse].mean():.2f}, "
            f"reach {learned['reach'][~worse].mean():.1f}"
        )
    for name in ("reach", "elbo"):
        corr = torch.corrcoef(torch.stack([learned["rmse"], learned[name]]))[0, 1].item()
        print(f"  correlation across seeds of ol_dpf's RMSE with its {name}: {corr:+.2f}")


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "overrides",
        nargs="*",
        help="further overrides of the reproduction config, e.g. filter.dynamics_linear_init=zero",
    )
    parser.add_argument("--d", type=int, choices=[2, 5, 10], default=2)
    parser.add_argument("--num-seeds", type=int, default=50)
    parser.add_argument("--steps", type=int, default=5000)
    parser.add_argument("--chunk", type=int, default=250, help="steps between records (a multiple of 10)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument(
        "--drift-steps", type=int, default=0, help="move the final clouds this many steps (0: skip)"
    )
    args = parser.parse_args()
    if args.chunk % 10 or args.steps % args.chunk:
        parser.error("--chunk must be a multiple of the window (10) and divide --steps")
    torch.set_num_threads(args.threads)
    cfg = _config(args)
    started = time.perf_counter()
    pre = pretrained_filter(cfg)
    set_online_hyperparameters(pre.optimizer, cfg.online.lr, cfg.online.beta2)
    print(
        f"paper lgssm{args.d}, bootstrap NF-DPF, measurement learned online; {len(cfg.seeds)} seeds, "
        f"{args.threads} thread(s); pre-trained in {time.perf_counter() - started:.0f} s; "
        f"overrides: {' '.join(args.overrides) or 'none'}"
    )
    frozen = _tail(run_chunks(cfg, pre, "pretrained", args.chunk)[0], args.chunk)
    learned_records, final_cloud = run_chunks(cfg, pre, "ol_dpf", args.chunk)
    learned = _tail(learned_records, args.chunk)
    print(
        f"last {TAIL} steps; reach in the dynamics' normalised units (mean bound {MEAN_BOUND:g}); "
        f"the true model's exact evidence: {_exact_window_evidence(cfg, pre):.2f} per window"
    )
    _report(frozen, learned, list(cfg.seeds))
    if args.drift_steps:
        _report_drift(cfg, pre, final_cloud, list(cfg.seeds), args.drift_steps)
    print(f"total {time.perf_counter() - started:.0f} s")


if __name__ == "__main__":
    main()
