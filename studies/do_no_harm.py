"""Does online learning do no harm, and does it adapt? The main job's methods behind the evidence gate.

For each seed it runs the main job's configuration twice, with the online learners behind the
evidence gate (``online.gate.enabled=true``, :mod:`oldpf_td.addons.gate`; pass ``online.gate.enabled=false``
for the plain learners): the no-shift control (``pretrain.stage=online``: pre-trained on the
online regime) and the shift (``a = +5 -> online_turn``). Beside each method, on the same
streams: the inverted observation and the true-model bootstrap filter (N = 100). It writes the
per-seed figures to ``seeds.csv`` in ``--out``, a summary to ``summary.md``, and prints it.

    python studies/do_no_harm.py                                   # seeds 0-9, 2 workers
    python studies/do_no_harm.py --seeds 0 1 --steps 1000 --out /tmp/harm online.gate.enabled=false
    python studies/do_no_harm.py --vectorised --seeds 0 1 2 3 4 --settings noshift online.gate.enabled=false

With ``--vectorised`` each setting's seeds run as one vectorised filter (one process a setting),
with the ESS and the gate's promotions pooled over the seeds.
"""

from __future__ import annotations

import argparse
import csv
import statistics
from multiprocessing import get_context
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir

from oldpf_td.experiments.baselines import INVERSION
from oldpf_td.experiments.cli import run_baselines
from oldpf_td.experiments.config_schema import refuse_moved_overrides
from oldpf_td.experiments.reporting import per_seed_rmse
from oldpf_td.experiments.runner import run_experiment
from oldpf_td.runtime import configure_cpu

CONFIGS = str(Path(__file__).resolve().parents[1] / "configs")
SETTINGS = {"noshift": ["pretrain.stage=online"], "shift": []}
METHODS = ("pretrained", "ol_dpf", "oracle")


def _task(job: tuple[str, list[int], list[str]]) -> list[dict[str, object]]:
    """One run, ``(setting, seeds, overrides)``: a row per seed, method and baseline. Several
    seeds run as one vectorised filter (``seeds=[...]``); its ESS and gate promotions are
    pooled over the seeds."""
    setting, seeds, overrides = job
    chosen = [f"seed={seeds[0]}"] if len(seeds) == 1 else [f"seeds=[{','.join(map(str, seeds))}]"]
    with initialize_config_dir(config_dir=CONFIGS, version_base="1.3"):
        cfg = compose(
            "online_tracking",
            overrides=["logger=none", "runtime.progress=false", *chosen, *SETTINGS[setting], *overrides],
        )
    configure_cpu(cfg.runtime.threads, cfg.runtime.flush_denormal, cfg.runtime.network_kernels)
    torch.manual_seed(seeds[0])
    rows = []
    for method, r in run_experiment(cfg).items():
        errors = r["errors"]
        promoted = sum(m.get("gate_promoted", 0.0) for m in r["metrics"])
        for i, (seed, rmse) in enumerate(zip(seeds, per_seed_rmse(errors), strict=True)):
            rows.append(
                {
                    "setting": setting,
                    "seed": seed,
                    "row": method,
                    "rmse": rmse,
                    "final": errors[i, -1000:].nanmean().item(),
                    "ess": r["ess"],
                    "elbo": r["window_evidence"][i].nanmean().item(),
                    "promoted": promoted,
                }
            )
    for name, b in run_baselines(cfg, seeds).items():
        if name in (INVERSION, "reference_N100"):
            for seed, rmse in zip(seeds, b["rmse_per_seed"], strict=True):
                rows.append({"setting": setting, "seed": seed, "row": name, "rmse": rmse})
    return rows


def _table(rows: list[dict[str, object]], setting: str) -> dict[str, dict[int, dict[str, object]]]:
    table: dict[str, dict[int, dict[str, object]]] = {}
    for row in rows:
        if row["setting"] == setting:
            table.setdefault(str(row["row"]), {})[int(row["seed"])] = row
    return table


def _summary(rows: list[dict[str, object]], seeds: list[int], settings: list[str]) -> str:
    lines = []
    for setting in settings:
        table = _table(rows, setting)
        frozen = table["pretrained"]
        inversion = table[INVERSION]
        lines += [
            f"\n### {setting}\n",
            "| row | median RMSE | min | max | median final-1,000 | median ESS | median ELBO / window | "
            "worst ratio to pretrained | median ratio to pretrained | below the inversion | promotions |",
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
        ]
        for name, by_seed in table.items():
            v = [float(by_seed[s]["rmse"]) for s in seeds]
            ratios = [float(by_seed[s]["rmse"]) / float(frozen[s]["rmse"]) for s in seeds]
            below = sum(float(by_seed[s]["rmse"]) < float(inversion[s]["rmse"]) for s in seeds)
            extra = ["", "", "", ""]
            if name in METHODS:
                extra = [
                    f"{statistics.median(float(by_seed[s]['final']) for s in seeds):.1f}",
                    f"{statistics.median(float(by_seed[s]['ess']) for s in seeds):.1f}",
                    f"{statistics.median(float(by_seed[s]['elbo']) for s in seeds):.1f}",
                    f"{statistics.median(float(by_seed[s]['promoted']) for s in seeds):.0f}",
                ]
            lines.append(
                f"| {name} | {statistics.median(v):.1f} | {min(v):.1f} | {max(v):.1f} | {extra[0]} | "
                f"{extra[1]} | {extra[2]} | {max(ratios):.2f} | {statistics.median(ratios):.2f} | "
                f"{below} / {len(seeds)} | {extra[3]} |"
            )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--seeds", type=int, nargs="+", default=list(range(10)))
    parser.add_argument("--steps", type=int, default=5000)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--settings", nargs="+", default=list(SETTINGS), choices=list(SETTINGS))
    parser.add_argument("--out", default="docs/results/data/do_no_harm")
    parser.add_argument(
        "--vectorised", action="store_true", help="run each setting's seeds as one vectorised filter"
    )
    parser.add_argument("overrides", nargs="*", help="hydra overrides for every run")
    args = parser.parse_args()
    refuse_moved_overrides(args.overrides)
    overrides = [f"steps={args.steps}", "online.gate.enabled=true", *args.overrides]
    groups = [args.seeds] if args.vectorised else [[seed] for seed in args.seeds]
    jobs = [(setting, seeds, overrides) for setting in args.settings for seeds in groups]
    rows: list[dict[str, object]] = []
    with get_context("spawn").Pool(args.workers) as pool:
        for result in pool.imap_unordered(_task, jobs):
            rows.extend(result)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    keys = ["setting", "seed", "row", "rmse", "final", "ess", "elbo", "promoted"]
    with (out / "seeds.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, keys)
        writer.writeheader()
        for row in sorted(rows, key=lambda r: (str(r["setting"]), int(r["seed"]), str(r["row"]))):
            writer.writerow({k: f"{v:.3f}" if isinstance(v, float) else v for k, v in row.items()})
    summary = _summary(rows, args.seeds, args.settings) + f"\n\nOverrides: {' '.join(overrides)}\n"
    (out / "summary.md").write_text(summary)
    print(summary)


if __name__ == "__main__":
    main()
