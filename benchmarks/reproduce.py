"""Reproduce the paper's Tables I-II and Figures 1-2 for many seeds, with optimal references.

    python benchmarks/reproduce.py                      # variant=code, 50 seeds, all settings
    python benchmarks/reproduce.py variant=paper
    python benchmarks/reproduce.py num_seeds=2 steps=300 settings=[lgssm2,tracking]   # a quick look

Writes ``table_<variant>.md``, ``table_<variant>.csv``, ``seeds_<variant>.csv`` (each seed's
pooled RMSE), ``errors_<variant>.pt`` (every per-step error) and one ``fig_<setting>_<variant>.png``
per setting into the hydra run folder. Each setting's seeds run as one vectorised ensemble;
``workers`` settings run in parallel processes with ``threads`` torch threads each.
"""

from __future__ import annotations

import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

import hydra
import torch
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from oldpf_td.reporting import member_pretraining_summary
from oldpf_td.reproduction import check_settings, expected_cost, plot_setting, run_setting, write_tables
from oldpf_td.runtime import configure_cpu


def _run(cfg: DictConfig, setting: str) -> dict:
    configure_cpu(cfg.threads, cfg.flush_denormal)
    started = time.perf_counter()
    result = run_setting(cfg, setting)
    result["seconds"] = time.perf_counter() - started
    return result


@hydra.main(config_path="../configs", config_name="reproduce", version_base="1.3")
def main(cfg: DictConfig) -> None:
    out_dir = Path(HydraConfig.get().runtime.output_dir)
    started = time.perf_counter()
    check_settings(cfg)
    settings = list(cfg.settings)
    if cfg.workers > 1 and len(settings) > 1:
        # Longest first, so that the last setting to start is a short one (results keep the
        # order of `settings`).
        order = sorted(settings, key=expected_cost, reverse=True)
        with ProcessPoolExecutor(max_workers=cfg.workers, mp_context=get_context("spawn")) as pool:
            by_setting = dict(zip(order, pool.map(_run, [cfg] * len(order), order)))
        results = [by_setting[setting] for setting in settings]
    else:
        results = [_run(cfg, setting) for setting in settings]
    for result in results:
        name = result["setting"]
        plot_setting(result, out_dir / f"fig_{name}_{cfg.variant}.png", title=f"{name} ({cfg.variant})")
        losses = torch.tensor(result["pretrain_losses"])
        epochs = losses.reshape(cfg.pretrain.epochs, -1).mean(1) if len(losses) else losses
        print(f"{name}: {result['seconds']:.0f} s; pre-training loss per epoch (sum over members)", end=" ")
        print(", ".join(f"{v:.4g}" for v in epochs.tolist()))
        print(f"{name}: {member_pretraining_summary(result['pretrain_member_losses'], result['seeds'])}")
    print(write_tables(results, out_dir, cfg.variant))
    torch.save(
        {
            r["setting"]: {
                "seeds": r["seeds"],
                "reference": r["reference"],
                "pretrain_losses": r["pretrain_losses"],
                "pretrain_member_losses": r["pretrain_member_losses"],
                **{m: v.get("errors") for m, v in r["methods"].items()},
            }
            for r in results
        },
        out_dir / f"errors_{cfg.variant}.pt",
    )
    print(f"total {time.perf_counter() - started:.0f} s with {cfg.workers} workers; written to {out_dir}")


if __name__ == "__main__":
    main()
