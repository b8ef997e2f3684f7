"""The main job: OL-DPF on the maneuvering-target tracking task.

Pre-trains an NF-DPF on trajectories with a = +5, then runs the frozen filter
(``pretrained``), online ELBO learning (``ol_dpf``) and the supervised oracle
(``oracle``) over a 5,000-step stream with a = -5, and reports pooled RMSE.

    python examples/online_tracking.py                        # defaults
    python examples/online_tracking.py seed=3 steps=1000 methods=[ol_dpf] logger=csv
    python examples/online_tracking.py -m seed=0,1,2          # a sweep
"""

from __future__ import annotations

import sys

import hydra
from omegaconf import DictConfig

from oldpf_td.experiments.cli import run_and_report
from oldpf_td.experiments.config_schema import refuse_moved_overrides


@hydra.main(config_path="../configs", config_name="online_tracking", version_base="1.3")
def main(cfg: DictConfig) -> None:
    run_and_report(cfg)


if __name__ == "__main__":
    refuse_moved_overrides(sys.argv[1:])
    main()
