"""How far a pre-trained filter drifts from the true state once its cloud is set to it.

    python studies/restart_drift.py setup=generic        # the paper's NF-DPF
    python studies/restart_drift.py setup=sensor         # generic flow dynamics, N = 100
    python studies/restart_drift.py                      # the main job's default (turn_state)

Pre-trains the filter of the main job's configuration (arguments are hydra overrides), then,
frozen, restarts it on the online stream every ``STRIDE`` steps with every particle at the
true state (what an exact label does with ``online.labels.assimilate=true``) and filters ``HORIZON``
steps on. Prints the median and mean full-state error ``k`` steps after the restart, beside
the constant guess at the prior's mean on the same steps. A filter whose error a few steps
after the truth is already that of the constant cannot be kept on track by sparse labels.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir
from tensordict import TensorDict

import oldpf_td.experiments.config_schema  # noqa: F401  (registers the configs' schema before compose)
from oldpf_td.experiments.run_pretraining import pretrained_filter
from oldpf_td.runtime import configure_cpu

CONFIGS = str(Path(__file__).resolve().parents[1] / "configs")
STRIDE, HORIZON = 100, 20
SHOWN = (1, 2, 3, 5, 10, 20)


def restart_errors(cfg) -> tuple[torch.Tensor, torch.Tensor]:
    """Full-state errors ``(R, HORIZON)`` of the frozen filter and of the prior-mean constant,
    over ``R`` restarts at the true state of seed ``cfg.seed``'s online stream."""
    torch.manual_seed(cfg.seed)
    pre = pretrained_filter(cfg)
    pf, data = pre.particle_filter, pre.data
    state, observation = data.stream.get("state")[0], data.stream.get("observation")[0]
    starts = range(STRIDE, state.shape[0] - HORIZON, STRIDE)
    obs = torch.stack([observation[s + 1 : s + 1 + HORIZON] for s in starts])
    truth = torch.stack([state[s + 1 : s + 1 + HORIZON] for s in starts])
    n = pf.num_particles
    x = torch.stack([state[s] for s in starts])[:, None, :].expand(-1, n, -1).contiguous()
    log_weight = torch.full(x.shape[:2], -math.log(n))
    particles = TensorDict({"x": x, "log_weight": log_weight}, batch_size=x.shape[:2])
    with torch.no_grad():
        outputs, _ = pf.filter(TensorDict({"observation": obs}, batch_size=obs.shape[:2]), particles)
    prior_mean = data.prior.sample(1, 10_000).mean(1)
    return (outputs["estimate"] - truth).norm(dim=-1), (prior_mean - truth).norm(dim=-1)


def main(overrides: list[str]) -> None:
    with initialize_config_dir(config_dir=CONFIGS, version_base="1.3"):
        cfg = compose("online_tracking", overrides=["logger=none", "runtime.progress=false", *overrides])
    configure_cpu(cfg.runtime.threads, cfg.runtime.flush_denormal, cfg.runtime.network_kernels)
    errors, constant = restart_errors(cfg)
    setting = " ".join(overrides) or "defaults"
    print(f"{errors.shape[0]} restarts at the true state, seed {cfg.seed}, {setting}")
    print("| steps after the restart | " + " | ".join(str(k) for k in SHOWN) + " |")
    print("| --- |" + " --- |" * len(SHOWN))
    for name, values in (("frozen filter, median", errors), ("constant (prior mean), median", constant)):
        print(f"| {name} | " + " | ".join(f"{values[:, k - 1].median():,.0f}" for k in SHOWN) + " |")
    print("| frozen filter, mean | " + " | ".join(f"{errors[:, k - 1].mean():,.0f}" for k in SHOWN) + " |")


if __name__ == "__main__":
    main(sys.argv[1:])
