"""The body of the online examples: run an experiment from a hydra config and report it."""

from __future__ import annotations

from pathlib import Path

from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

import oldpf_td.experiments.config_schema  # noqa: F401  (registers the configs' schema for hydra.main)
from oldpf_td.experiments.baselines import INVERSION, baseline_errors
from oldpf_td.experiments.registry import experiment_data
from oldpf_td.experiments.reporting import (
    baseline_summaries,
    format_baselines,
    format_table,
    member_pretraining_summary,
    plot_rmse,
    pretraining_summary,
    write_results,
)
from oldpf_td.experiments.runner import run_experiment
from oldpf_td.loggers import close_logger, make_logger
from oldpf_td.runtime import configure_cpu

__all__ = ["pretraining_time", "run_and_report", "run_baseline_errors", "run_baselines"]


def run_and_report(cfg: DictConfig) -> dict:
    """Run ``cfg`` and write ``results.json`` and ``rmse.png`` into the hydra run folder."""
    configure_cpu(cfg.runtime.threads, cfg.runtime.flush_denormal, cfg.runtime.network_kernels)
    out_dir = Path(HydraConfig.get().runtime.output_dir)
    config = OmegaConf.to_container(cfg, resolve=True)
    name = f"{cfg.experiment.name}-{cfg.experiment.variant}-seed{cfg.seed}"
    logger = make_logger(cfg.logger.kind, name, out_dir / "logs", config=config, project=cfg.logger.project)
    try:
        results = run_experiment(cfg, logger=logger, progress=cfg.runtime.progress)
    finally:
        close_logger(logger)
    first = next(iter(results.values()), {})
    print(first.get("pretrain_summary") or pretraining_summary(first.get("pretrain_losses", [])))
    print(pretraining_time(first))
    if cfg.seeds:
        print(member_pretraining_summary(first.get("pretrain_member_losses", []), list(cfg.seeds)))
    if cfg.pretrain.keep_best:
        print("keep_best: each seed's filter is the one of its lowest pre-training loss")
    seeds = list(cfg.seeds or [cfg.seed])
    errors = run_baseline_errors(cfg, seeds)
    baselines = baseline_summaries(errors)
    print(format_table(results))
    print(format_baselines(baselines))
    write_results(results, out_dir / "results.json", seeds, baselines)
    plotted = {key: value for key, value in errors.items() if key == INVERSION or key.startswith("reference")}
    plot_rmse(results, out_dir / "rmse.png", cfg.online.window_length, title=name, baselines=plotted)
    print(f"results written to {out_dir}")
    return results


def pretraining_time(result: dict) -> str:
    """How long the pre-trained filter took to get: trained, or loaded from the checkpoint folder.

    >>> pretraining_time({"pretrain_wall_time": 0.01, "pretrain_loaded_from": "ckpt/pretraining.pt"})
    'pre-training: loaded from ckpt/pretraining.pt in 0.01 s, not trained again'
    >>> pretraining_time({"pretrain_wall_time": 42.0, "pretrain_loaded_from": None})
    'pre-training: 42.0 s'
    """
    seconds, source = result.get("pretrain_wall_time", float("nan")), result.get("pretrain_loaded_from")
    if source:
        return f"pre-training: loaded from {source} in {seconds:.2f} s, not trained again"
    return f"pre-training: {seconds:.1f} s"


def run_baseline_errors(cfg: DictConfig, seeds: list[int]) -> dict:
    """The per-step errors of :func:`~oldpf_td.experiments.baselines.baseline_errors` on the run's streams."""
    references = list(cfg.baselines.references)
    data = experiment_data(cfg, seeds)
    return baseline_errors(data, cfg.experiment.variant, references)


def run_baselines(cfg: DictConfig, seeds: list[int]) -> dict:
    """The summaries of :func:`run_baseline_errors` (``rmse``, ``rmse_final``, ``rmse_per_seed``)."""
    return baseline_summaries(run_baseline_errors(cfg, seeds))
