"""Where online learning stops: the gradient norm of each learned group, window by window.

    python studies/gradient_trace.py                                  # main job, seed 0, 1,000 steps
    python studies/gradient_trace.py filter.defensive_fraction=null   # without the defensive share

Runs ``ol_dpf`` on the main job's configuration (arguments are hydra overrides) with a hook
that records, after every optimiser step, the gradient norm of each learned parameter group
(by module path), and prints the pooled RMSE, the count of windows whose whole gradient is
zero, and the norms at a few windows.
"""

from __future__ import annotations

import collections
import sys
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir

import oldpf_td.experiments.config_schema  # noqa: F401  (registers the configs' schema before compose)
from oldpf_td.experiments import runner
from oldpf_td.online import AfterEachStep
from oldpf_td.runtime import configure_cpu

CONFIGS = str(Path(__file__).resolve().parents[1] / "configs")
SHOWN = (0, 10, 25, 49, 50, 51, 60, 70, 80, 90, 99)


def _recorder(trace: list[dict[str, float]]):
    def record(learner, index: int) -> None:
        squares: dict[str, float] = collections.defaultdict(float)
        for name, parameter in learner.particle_filter.named_parameters():
            if parameter.grad is not None:
                squares[".".join(name.split(".")[:6])] += float(parameter.grad.square().sum())
        trace.append({group: value**0.5 for group, value in squares.items()})

    return record


def main() -> None:
    overrides = [
        "logger=none",
        "runtime.progress=false",
        "seed=0",
        "methods=[ol_dpf]",
        "steps=1000",
        *sys.argv[1:],
    ]
    with initialize_config_dir(config_dir=CONFIGS, version_base="1.3"):
        cfg = compose("online_tracking", overrides=overrides)
    configure_cpu(cfg.runtime.threads, cfg.runtime.flush_denormal, cfg.runtime.network_kernels)
    trace: list[dict[str, float]] = []
    learner_init = runner.OnlineLearner.__init__

    def with_recorder(self, *args, **kwargs):
        plugins = [*kwargs.pop("plugins", ()), AfterEachStep(_recorder(trace))]
        learner_init(self, *args, plugins=plugins, **kwargs)

    runner.OnlineLearner.__init__ = with_recorder
    torch.manual_seed(cfg.seed)
    result = runner.run_experiment(cfg)["ol_dpf"]
    groups = sorted({group for norms in trace for group in norms})
    zero = sum(all(value == 0.0 for value in norms.values()) for norms in trace)
    print(f"pooled RMSE {result['rmse']:.1f}; windows with a zero gradient: {zero} of {len(trace)}")
    print("window | " + " | ".join(groups))
    for index in SHOWN:
        if index < len(trace):
            print(f"{index} | " + " | ".join(f"{trace[index].get(g, float('nan')):.2g}" for g in groups))


if __name__ == "__main__":
    main()
