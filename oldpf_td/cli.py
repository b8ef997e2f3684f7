"""The body of the online examples: run an experiment from a hydra config and report it."""

from __future__ import annotations

from pathlib import Path

import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from oldpf_td.experiments import run_experiment
from oldpf_td.loggers import close_logger, make_logger
from oldpf_td.reporting import format_table, plot_rmse, write_results

__all__ = ["run_and_report"]


def run_and_report(cfg: DictConfig) -> dict:
    """Run ``cfg`` and write ``results.json`` and ``rmse.png`` into the hydra run folder."""
    torch.set_num_threads(cfg.threads)
    out_dir = Path(HydraConfig.get().runtime.output_dir)
    config = OmegaConf.to_container(cfg, resolve=True)
    name = f"{cfg.experiment.name}-{cfg.experiment.variant}-seed{cfg.seed}"
    logger = make_logger(cfg.logger.kind, name, out_dir / "logs", config=config, project=cfg.logger.project)
    try:
        results = run_experiment(cfg, logger=logger, progress=cfg.progress)
    finally:
        close_logger(logger)
    print(format_table(results))
    write_results(results, out_dir / "results.json")
    plot_rmse(results, out_dir / "rmse.png", cfg.window_length, title=name)
    print(f"results written to {out_dir}")
    return results
