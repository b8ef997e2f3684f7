"""OL-DPF on the multivariate linear Gaussian model (experiment.d=2|5|10).

Pre-trains on the pre-training parameters, then runs the three methods online on a
stream from the online parameters and reports pooled RMSE.

    python examples/online_lgssm.py experiment.d=5 experiment.variant=paper
    python examples/online_lgssm.py -m experiment.d=2,5,10 seed=0,1
"""

from __future__ import annotations

import sys

import hydra
from omegaconf import DictConfig

from oldpf_td.experiments.cli import run_and_report
from oldpf_td.experiments.config_schema import refuse_moved_overrides


@hydra.main(config_path="../configs", config_name="online_lgssm", version_base="1.3")
def main(cfg: DictConfig) -> None:
    run_and_report(cfg)


if __name__ == "__main__":
    refuse_moved_overrides(sys.argv[1:])
    main()
