"""Where a pre-trained tracking filter's estimates go: estimate, truth and the estimate in the
networks' normalised units, at a few steps of one seed's online stream.

    python studies/tracking_estimates.py --seed 10 --steps 300

The learned means are soft-bounded to ``nfdpf.MEAN_BOUND`` normalised units; an estimate near
that bound has run away from every observation.
"""

from __future__ import annotations

import argparse

import torch
from omegaconf import OmegaConf

from oldpf_td.data.windows import RollingWindows
from oldpf_td.experiments.config_schema import TrackingExperimentConfig
from oldpf_td.experiments.filters_from_config import make_filter
from oldpf_td.experiments.registry import make_data
from oldpf_td.experiments.tasks.tracking.models import tracking_state_normaliser
from oldpf_td.offline import pretrain
from oldpf_td.optim import make_optimizer


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=10)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--variant", default="code")
    parser.add_argument("--at", type=int, nargs="+", default=[0, 5, 10, 20, 30, 40, 60, 100, 200, 299])
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    experiment = TrackingExperimentConfig(variant=args.variant)
    data = make_data(experiment, [args.seed], args.steps, 500, 50)
    pf = make_filter(data, OmegaConf.load("configs/filter/nf.yaml"), 100)
    optimizer = make_optimizer(pf.parameters(), lr=0.005)
    pretrain(pf, data.pretrain, optimizer, generator=torch.Generator().manual_seed(args.seed))
    normaliser = tracking_state_normaliser(data.pretrain.get("state"))
    torch.manual_seed(args.seed + 1)
    estimates, particles = [], None
    with torch.no_grad():
        for window in RollingWindows(data.stream, 10):
            outputs, particles = pf.filter(window, particles)
            estimates.append(outputs.get("estimate"))
    estimate, truth = torch.cat(estimates, 1)[0], data.stream.get("state")[0]
    print(f"seed {args.seed} ({args.variant}): pooled RMSE {(estimate - truth).norm(dim=-1).mean():.1f}")
    columns = f"{'estimate (x1, x2, v1, v2)':<30} {'truth (x1, x2, v1, v2)':<30}"
    print(f"{'t':>5} {'error':>7}  {columns} normalised estimate")
    for t in (t for t in args.at if t < args.steps):
        z = normaliser(estimate[t])
        est = ", ".join(f"{v:.0f}" for v in estimate[t, :4].tolist())
        tru = ", ".join(f"{v:.0f}" for v in truth[t, :4].tolist())
        print(f"{t:>5} {(estimate[t] - truth[t]).norm():>7.0f}  {est:<30} {tru:<30} {z.numpy().round(1)}")


if __name__ == "__main__":
    main()
