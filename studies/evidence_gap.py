"""How close the online ELBO gets to the true model's exact evidence (linear Gaussian model).

    python studies/evidence_gap.py steps=2000 "methods=[pretrained,ol_dpf]"
    python studies/evidence_gap.py experiment.variant=paper "seeds=[0,1,2]"
    python studies/evidence_gap.py experiment.variant=paper "seeds=[0,1,2]" pretrain.stage=online

Arguments are hydra overrides of ``configs/online_lgssm.yaml``. For each method it prints the
pooled RMSE and the ELBO per window (the mean over windows of the window's log-evidence
estimate; over all windows and over the last quarter), next to the exact log-evidence per window
that a Kalman filter computes on the same observations, with the true online parameters and with
the pre-training ones. An ELBO is, in expectation, below its own model's log-evidence, which on
average over a long stream is at most the true model's. So a learned filter whose ELBO comes
within a nat or so of the Kalman figure predicts the observations about as well as the true
model does; if its RMSE is still far from the Kalman filter's, what it learned is another
coordinate system for the state, not a worse model of ``y``. With ``pretrain.stage=online`` the
filters are pre-trained on the online model itself (the online stream, and so the Kalman
figures, do not change).
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir

import oldpf_td.experiments.config_schema  # noqa: F401  (registers the configs' schema before compose)
from oldpf_td.data.kalman import KalmanResult, kalman_filter
from oldpf_td.data.lgssm import lgssm_params
from oldpf_td.experiments.registry import experiment_data
from oldpf_td.experiments.runner import run_experiment

CONFIGS = Path(__file__).resolve().parent.parent / "configs"


def _config(overrides: list[str]):
    with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"):
        return compose("online_lgssm", overrides=["logger=none", "runtime.progress=false", *overrides])


def kalman_evidence_per_window(cfg, observations: torch.Tensor, stage: str) -> tuple[float, KalmanResult]:
    """Exact log-evidence per window (steps 1.., as the filter skips y_0), mean over streams."""
    params = lgssm_params(cfg.experiment.d, stage=stage, variant=cfg.experiment.variant, dtype=torch.float64)
    result = kalman_filter(params, observations.double())
    windows = observations.shape[1] / cfg.online.window_length
    return (result.log_likelihood_increments[:, 1:].sum(1) / windows).mean().item(), result


def main() -> None:
    cfg = _config(sys.argv[1:])
    if cfg.study.obs_norm:
        raise ValueError("the exact evidence is of the raw observations: run with online_obs_norm=false")
    torch.set_num_threads(cfg.runtime.threads)
    seeds = list(cfg.seeds or [cfg.seed])
    data = experiment_data(cfg, seeds)
    observations, states = data.stream.get("observation"), data.stream.get("state")
    exact, kalman = kalman_evidence_per_window(cfg, observations, "online")
    exact_pretrain, _ = kalman_evidence_per_window(cfg, observations, "pretrain")
    kalman_rmse = (kalman.means - states.double()).norm(dim=-1).mean().item()
    results = run_experiment(cfg)
    print(
        f"LGSSM d={cfg.experiment.d}, variant {cfg.experiment.variant}, seeds {seeds}, {cfg.steps} steps, "
        f"window {cfg.online.window_length}, online.learn {list(cfg.online.learn)}, "
        f"torch threads {cfg.runtime.threads}"
    )
    print(f"{'filter':<28} {'pooled RMSE':>12} {'ELBO/window':>12} {'last quarter':>13} {'mean ESS':>9}")
    print(f"{'Kalman, online parameters':<28} {kalman_rmse:>12.3f} {exact:>12.2f} {'(exact)':>13}")
    print(f"{'Kalman, pre-training params':<28} {'':>12} {exact_pretrain:>12.2f} {'(exact)':>13}")
    for method, result in results.items():
        evidence = [m["log_evidence"] for m in result["metrics"]]
        quarter = evidence[-max(1, len(evidence) // 4) :]
        print(
            f"{method:<28} {result['rmse']:>12.3f} {sum(evidence) / len(evidence):>12.2f} "
            f"{sum(quarter) / len(quarter):>13.2f} {result['ess']:>9.1f}"
        )


if __name__ == "__main__":
    main()
