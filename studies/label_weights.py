"""How the label weight, score and scale of ``semi`` move its error (the label curve's diagnosis).

    python studies/label_weights.py lgssm2 0.01,0.1,1 1,100
    python studies/label_weights.py tracking_generic 0.01 1 labels.score=robust

For each label fraction p and weight it runs ``semi`` on seeds 0-9 in one vectorised pass (the
setting's streams, as ``benchmarks/label_curve.py`` runs them) and prints the median and the
worst seed's pooled RMSE. Further arguments are hydra overrides (``labels.score``,
``labels.scale``, ...).
"""

from __future__ import annotations

import argparse
import itertools
import statistics
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir

from oldpf_td.experiments import run_experiment
from oldpf_td.reporting import per_seed_rmse
from oldpf_td.runtime import configure_cpu

CONFIGS = str(Path(__file__).resolve().parents[1] / "configs")
SETTINGS = {
    "lgssm2": ("online_lgssm", ["experiment.d=2", "experiment.variant=paper"]),
    "lgssm10": ("online_lgssm", ["experiment.d=10", "experiment.variant=paper"]),
    "tracking_generic": ("online_tracking", ["setup=generic"]),
    "tracking": ("online_tracking", []),
}


def _numbers(text: str) -> list[float]:
    return [float(value) for value in text.split(",")]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("setting", choices=list(SETTINGS))
    parser.add_argument("fractions", type=_numbers, help="comma-separated label fractions")
    parser.add_argument("weights", type=_numbers, help="comma-separated label weights")
    parser.add_argument("--seeds", type=int, nargs="+", default=list(range(10)))
    parser.add_argument("overrides", nargs="*", help="hydra overrides for every run")
    args = parser.parse_args()
    name, fixed = SETTINGS[args.setting]
    for fraction, weight in itertools.product(args.fractions, args.weights):
        overrides = [
            "logger=none",
            "progress=false",
            *fixed,
            f"seeds={args.seeds}",
            "methods=[semi]",
            f"labels.fraction={fraction}",
            f"labels.weight={weight}",
            *args.overrides,
        ]
        with initialize_config_dir(config_dir=CONFIGS, version_base="1.3"):
            cfg = compose(name, overrides=overrides)
        configure_cpu(cfg.threads, cfg.flush_denormal)
        torch.manual_seed(args.seeds[0])
        values = per_seed_rmse(run_experiment(cfg)["semi"]["errors"])
        extra = " ".join(args.overrides)
        print(
            f"{args.setting} p={fraction} weight={weight} {extra}: "
            f"median {statistics.median(values):.3f} worst {max(values):.3f}",
            flush=True,
        )


if __name__ == "__main__":
    main()
