"""Why the main job's shift is not learned: each online objective's error, split into position,
velocity and turn rate, beside its evidence, on one seed.

Each row is one run of the main job (``configs/online_tracking.yaml``, a = +5 -> -5) with the
overrides named; the recorded estimates are split into the position, velocity and turn-rate
errors. ``oracle_memory`` is the teacher-forced oracle (``oracle_likelihood``) whose loss takes
the labels of the last ``memory`` windows, defined here for the study. Rows run in parallel
(``--workers``), one thread each; the table is printed and written to ``--out``.

    python studies/shift_objectives.py                    # seed 0, every row
    python studies/shift_objectives.py --rows plain gate --seed 1
"""

from __future__ import annotations

import argparse
from multiprocessing import get_context
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir
from tensordict import TensorDict, TensorDictBase

import oldpf_td.experiments.registry as tasks
import oldpf_td.experiments.runner as experiments
import oldpf_td.online as online
from oldpf_td.experiments.config_schema import refuse_moved_overrides
from oldpf_td.methods import Method, register_method
from oldpf_td.objectives import WindowLikelihoodLoss
from oldpf_td.runtime import configure_cpu

CONFIGS = str(Path(__file__).resolve().parents[1] / "configs")
SG = ["filter.resampling_gradient=stop_gradient", "online.lr=0.0005"]
KIN = ["filter.dynamics=kinematic"]
ROWS = {
    "plain": (["methods=[pretrained,ol_dpf]"], 0),
    "gate": (["methods=[ol_dpf]", "online.gate.enabled=true"], 0),
    "stop_gradient": (["methods=[ol_dpf]", *SG], 0),
    "stop_gradient_gate": (["methods=[ol_dpf]", *SG, "online.gate.enabled=true"], 0),
    "kinematic": (["methods=[pretrained,ol_dpf]", *KIN], 0),
    "kinematic_gate": (["methods=[ol_dpf]", *KIN, "online.gate.enabled=true"], 0),
    "likelihood": (["methods=[oracle_likelihood]"], 0),
    "likelihood_lr5e-4": (["methods=[oracle_likelihood]", "online.lr=0.0005"], 0),
    "likelihood_lr1e-4": (["methods=[oracle_likelihood]", "online.lr=0.0001"], 0),
    "memory20": (["methods=[oracle_memory]", "online.lr=0.002", "online.steps_per_window=2"], 20),
    "memory20_lr5e-3": (["methods=[oracle_memory]", "online.lr=0.005", "online.steps_per_window=3"], 20),
    "memory50": (["methods=[oracle_memory]", "online.lr=0.002", "online.steps_per_window=3"], 50),
}


class MemoryLikelihoodLoss(WindowLikelihoodLoss):
    """``oracle_likelihood`` whose loss takes the labels of the last ``memory`` windows (the
    window's further passes, ``steps_per_window > 1``, do not add it again)."""

    def __init__(self, particle_filter, ensemble_size, memory: int) -> None:
        super().__init__(particle_filter, ensemble_size)
        self.memory, self.recent, self.seen = memory, [], None

    def forward(self, tensordict: TensorDictBase, particles: TensorDictBase | None = None) -> TensorDict:
        with torch.no_grad():
            filtered = self.filtering(tensordict, particles)
        observation = tensordict.get("observation")
        if observation is not self.seen:
            self.seen = observation
            self.recent = [*self.recent, tensordict.select("state", "observation").clone()][-self.memory :]
        same_length = [w for w in self.recent if w.batch_size[1] == tensordict.batch_size[1]]
        fit = self.likelihood(torch.cat(same_length, 1))
        out = filtered.exclude("loss_elbo")
        out.set("loss_likelihood", fit.get("loss_likelihood"))
        return out


def _split(estimate: torch.Tensor, state: torch.Tensor) -> tuple[float, float, float]:
    error = estimate - state
    return (
        error[..., :2].norm(dim=-1).mean().item(),
        error[..., 2:4].norm(dim=-1).mean().item(),
        error[..., 4].abs().mean().item(),
    )


def _run(job: tuple[str, int, list[str]]) -> list[str]:
    name, seed, extra = job
    overrides, memory = ROWS[name]
    if memory:
        register_method(
            Method("oracle_memory", lambda pf, e, o: MemoryLikelihoodLoss(pf, e, memory), needs=("state",))
        )
    records: list[tuple[torch.Tensor, torch.Tensor]] = []
    plain_errors = online.step_errors

    def recording(estimate: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        records.append((estimate.detach().clone(), state.detach().clone()))
        return plain_errors(estimate, state)

    online.step_errors = recording
    with initialize_config_dir(config_dir=CONFIGS, version_base="1.3"):
        cfg = compose(
            "online_tracking",
            overrides=["logger=none", "runtime.progress=false", f"seed={seed}", *overrides, *extra],
        )
    configure_cpu(cfg.runtime.threads, cfg.runtime.flush_denormal, cfg.runtime.network_kernels)
    torch.manual_seed(seed)
    results = experiments.run_experiment(cfg)
    per_method = len(records) // len(cfg.methods)
    lines = []
    for i, method in enumerate(cfg.methods):
        chunk = records[i * per_method : (i + 1) * per_method]
        estimate, state = torch.cat([c[0] for c in chunk], 1), torch.cat([c[1] for c in chunk], 1)
        r = results[method]
        position, velocity, turn = _split(estimate, state)
        lines.append(
            f"| {name}: {method} | {r['rmse']:.1f} | {r['rmse_final']:.1f} | {position:.1f} | "
            f"{velocity:.1f} | {turn:.3f} | {r['ess']:.1f} | {r['log_evidence']:.1f} |"
        )
    if name == "plain":
        data = tasks.experiment_data(cfg, [seed])
        inverted, state = data.task.inversion(data), data.stream.get("state")
        position, velocity, turn = _split(inverted, state)
        total = (inverted - state).norm(dim=-1)
        lines.append(
            f"| observation_inversion | {total.mean().item():.1f} | {total[:, -1000:].mean().item():.1f} | "
            f"{position:.1f} | {velocity:.1f} | {turn:.3f} | | |"
        )
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--rows", nargs="+", default=list(ROWS), choices=list(ROWS))
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", default="docs/results/data/shift_objectives")
    parser.add_argument("overrides", nargs="*", help="hydra overrides for every run")
    args = parser.parse_args()
    refuse_moved_overrides(args.overrides)
    jobs = [(name, args.seed, args.overrides) for name in args.rows]
    with get_context("spawn").Pool(args.workers) as pool:
        lines = [line for rows in pool.map(_run, jobs) for line in rows]
    header = [
        "| run: method | pooled RMSE | final 1,000 | position | velocity | turn rate | mean ESS "
        "| ELBO / window |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    table = "\n".join([*header, *lines]) + "\n"
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"seed{args.seed}.md").write_text(table)
    print(table)


if __name__ == "__main__":
    main()
