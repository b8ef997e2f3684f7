"""Which term of the importance weight sets each method's online ELBO.

    python studies/weight_terms.py "seeds=[0]" pretrain.stage=online "methods=[pretrained,oracle]"

Arguments are hydra overrides of ``configs/online_tracking.yaml`` (``--config online_lgssm``
first for the linear Gaussian model). It pre-trains once, then runs each method online as
:func:`oldpf_td.experiments.runner.run_experiment` does, recording at every step the three terms
of the log-weight of each proposed particle, ``log p(y | x)`` (``log_likelihood``),
``log f(x | x_prev)`` (``log_transition``) and ``log q(x | x_prev, y)`` (``log_proposal``),
as the filter's weigh module receives them. Over the second half of the stream it prints, per
method, the median over steps of each term's mean over particles, and the quantiles of the
step's log-evidence ``log mean_i w_i``. An ELBO that is orders of magnitude low while the
error is fine shows here which density the method has made inconsistent with its particles.
"""

from __future__ import annotations

import copy
import sys
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir

import oldpf_td.experiments.config_schema  # noqa: F401  (registers the configs' schema before compose)
from oldpf_td.experiments.filters_from_config import learned_components
from oldpf_td.experiments.run_pretraining import pretrained_filter
from oldpf_td.experiments.runner import frozen_components, set_online_hyperparameters
from oldpf_td.online import LearningOptions, OnlineLearner

CONFIGS = Path(__file__).resolve().parent.parent / "configs"
TERMS = ("log_likelihood", "log_transition", "log_proposal")


def _config(argv: list[str]):
    name = "online_tracking"
    if argv[:1] == ["--config"]:
        name, argv = argv[1], argv[2:]
    with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"):
        return compose(name, overrides=["logger=none", "runtime.progress=false", *argv])


def record_terms(particle_filter, run) -> list[dict[str, torch.Tensor]]:
    """Run ``run()`` with a hook on the weigh module; each step's terms, shape ``(B, N)``."""
    steps: list[dict[str, torch.Tensor]] = []

    def hook(module, args) -> None:
        tensordict = args[0]
        steps.append({k: tensordict.get(k).detach() for k in TERMS if k in tensordict.keys()})

    handle = particle_filter.step.module["weigh"].register_forward_pre_hook(hook)
    try:
        run()
    finally:
        handle.remove()
    return steps


def summarise_terms(steps: list[dict[str, torch.Tensor]], num_particles: int) -> dict[str, float]:
    """Medians over ``steps`` of each term's particle mean, and log-evidence quantiles."""
    summary = {k: torch.stack([s[k].mean() for s in steps]).median().item() for k in steps[0]}
    log_weight = torch.stack(
        [s["log_likelihood"] + s.get("log_transition", 0.0) - s["log_proposal"] for s in steps]
    )
    evidence = (torch.logsumexp(log_weight, -1) - torch.log(torch.tensor(float(num_particles)))).flatten()
    for q in (0.01, 0.1, 0.5):
        summary[f"log_evidence_q{q:g}"] = torch.quantile(evidence, q).item()
    return summary


def main(argv: list[str]) -> None:
    cfg = _config(argv)
    pre = pretrained_filter(cfg)
    particle_filter, optimizer = pre.particle_filter, pre.optimizer
    model_state, optimizer_state = (
        copy.deepcopy(particle_filter.state_dict()),
        copy.deepcopy(optimizer.state_dict()),
    )
    seeds = list(cfg.seeds or [cfg.seed])
    for method in cfg.methods:
        particle_filter.load_state_dict(model_state)
        optimizer.load_state_dict(copy.deepcopy(optimizer_state))
        set_online_hyperparameters(optimizer, cfg.online.lr, cfg.online.beta2)
        torch.manual_seed(seeds[0] + 1)
        learner = OnlineLearner(
            particle_filter,
            method,
            None if method == "pretrained" else optimizer,
            window_length=cfg.online.window_length,
            options=LearningOptions(ensemble_size=pre.data.ensemble_size),
        )
        result = {}

        def run(learner=learner, method=method, result=result) -> None:
            with frozen_components(particle_filter, learned_components(cfg, method)):
                result["run"] = learner.run(pre.data.stream)

        steps = record_terms(particle_filter, run)
        summary = summarise_terms(steps[len(steps) // 2 :], cfg.num_particles)
        errors = result["run"].errors
        second_half = errors[:, errors.shape[1] // 2 :].mean().item()
        ess = [m["ess"] for m in result["run"].metrics]
        print(
            f"{method}: pooled RMSE {errors.mean().item():.1f} (second half {second_half:.1f}), "
            f"mean ESS {sum(ess) / len(ess):.2f}"
        )
        print("  " + ", ".join(f"{k} {v:.1f}" for k, v in summary.items()))


if __name__ == "__main__":
    main(sys.argv[1:])
