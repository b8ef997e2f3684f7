"""Reproduce the paper's Tables I-II and Figures 1-2 for many seeds, with optimal references.

    python benchmarks/reproduce.py -m                   # variant=code, 50 seeds, all settings, 2 at once
    python benchmarks/reproduce.py -m variant=paper workers=4
    python benchmarks/reproduce.py -m hydra/launcher=submitit_slurm   # one Slurm job per setting
    python benchmarks/reproduce.py num_seeds=2 steps=300 settings=[lgssm2,tracking]   # a quick look

With ``-m`` each setting of ``settings`` is one hydra job (``setting=<name>``), the long ones
first: hydra's joblib launcher runs ``workers`` of them at once on this machine
(``configs/hydra/launcher/local.yaml``), or ``hydra/launcher=submitit_slurm`` submits them to a
Slurm cluster (the ``cluster`` extra, docs/sweeps.md). Each job saves ``result_<setting>.pt`` in
its job folder, and at the end the callback :class:`oldpf_td.experiments.reproduction.CollectResults`
gathers them into the sweep folder. Without ``-m`` the settings run one after another in this
process, into the run folder; ``setting=<name>`` alone runs one setting and saves its result.

Either way the folder gets ``table_<variant>.md``, ``table_<variant>.csv``, ``seeds_<variant>.csv``
(each seed's pooled RMSE), ``errors_<variant>.pt`` (every per-step error) and one
``fig_<setting>_<variant>.png`` per setting, in the order of ``settings``. Each setting's seeds
run as one vectorised ensemble with ``runtime.threads`` torch threads; a setting's figures do not depend
on which other settings ran before it in the same process, so on one machine the ``-m`` tables
are the single run's, number for number (``tests/test_reproduction.py``).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from oldpf_td.experiments.config_schema import refuse_moved_overrides
from oldpf_td.experiments.reproduction import (
    check_settings,
    run_setting,
    save_result,
    setting_summary,
    write_outputs,
)
from oldpf_td.runtime import configure_cpu


def _run(cfg: DictConfig, setting: str) -> dict[str, Any]:
    started = time.perf_counter()
    result = run_setting(cfg, setting)
    result["seconds"] = time.perf_counter() - started
    print(setting_summary(result, cfg.pretrain.epochs))
    return result


@hydra.main(config_path="../configs", config_name="reproduce", version_base="1.3")
def main(cfg: DictConfig) -> None:
    out_dir = Path(HydraConfig.get().runtime.output_dir)
    started = time.perf_counter()
    check_settings(cfg)
    configure_cpu(cfg.runtime.threads, cfg.runtime.flush_denormal, cfg.runtime.network_kernels)
    if cfg.setting is not None:  # one job of a sweep: the callback gathers the results
        print(f"saved {save_result(_run(cfg, cfg.setting), out_dir)}")
        return
    results = [_run(cfg, setting) for setting in cfg.settings]
    print(write_outputs(results, out_dir, cfg))
    print(f"total {time.perf_counter() - started:.0f} s; written to {out_dir}")


if __name__ == "__main__":
    refuse_moved_overrides(sys.argv[1:])
    main()
