"""The tracking targets on seeds 0-9: the main job's default beside the generic NF-DPF and the baselines.

For each seed it runs the main job's configuration (``configs/online_tracking.yaml``, under
the a = +5 -> -5 shift), its no-shift control (``pretrain.stage=online``, the frozen filter
only) and, in one vectorised pass over the seeds, the paper's generic configuration
(``setup=generic``); beside them, on the same streams, the true-model bootstrap filters
(N = 100 and 10,000), the constant at the prior's mean and the (unattainable) constant at
each stream's mean. It writes each seed's pooled RMSE to ``seeds.csv`` and a summary table
to ``summary.md`` in ``--out``, and prints the summary.

    python studies/tracking_targets.py                      # seeds 0-9, 2 workers, 1 thread each
    python studies/tracking_targets.py --seeds 0 1 --steps 1000 --out /tmp/targets
    python studies/tracking_targets.py --default-only --workers 1 --out /tmp/t2 runtime.threads=2
                                                               # extra overrides go to every run
"""

from __future__ import annotations

import argparse
import csv
import math
import statistics
from multiprocessing import get_context
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir

from oldpf_td.experiments.cli import run_baselines
from oldpf_td.experiments.config_schema import refuse_moved_overrides
from oldpf_td.experiments.reporting import per_seed_rmse
from oldpf_td.experiments.runner import run_experiment
from oldpf_td.runtime import configure_cpu

CONFIGS = str(Path(__file__).resolve().parents[1] / "configs")
LOST = 2000.0  # a seed whose pooled RMSE is above this has lost the target


def _config(overrides: list[str]):
    with initialize_config_dir(config_dir=CONFIGS, version_base="1.3"):
        return compose("online_tracking", overrides=["logger=none", "runtime.progress=false", *overrides])


def _task(job: tuple[str, list[int], list[str]]) -> dict[str, dict[int, float]]:
    """One run: ``(kind, seeds, overrides)``; returns ``{column: {seed: pooled RMSE}}``."""
    kind, seeds, overrides = job
    if kind == "generic":
        cfg = _config(["setup=generic", f"seeds={seeds}", *overrides])
    elif kind == "control":
        cfg = _config([f"seed={seeds[0]}", "pretrain.stage=online", "methods=[pretrained]", *overrides])
    else:
        cfg = _config([f"seed={seeds[0]}", *overrides])
    configure_cpu(cfg.runtime.threads, cfg.runtime.flush_denormal, cfg.runtime.network_kernels)
    torch.manual_seed(seeds[0])
    results = run_experiment(cfg)
    columns: dict[str, dict[int, float]] = {}
    for method, r in results.items():
        values = per_seed_rmse(r["errors"]) if "errors" in r else [math.nan] * len(seeds)
        name = {"generic": f"generic_{method}", "control": "control_pretrained"}.get(kind, method)
        columns[name] = dict(zip(seeds, values))
    if kind == "default":
        for name, b in run_baselines(cfg, seeds).items():
            columns[name] = dict(zip(seeds, b["rmse_per_seed"]))
    return columns


def _summary(table: dict[str, dict[int, float]], seeds: list[int]) -> str:
    lines = [
        "| row | median | pooled (mean over seeds) | min | max | lost (> 2,000) |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for name, values in table.items():
        v = [values[s] for s in seeds if s in values]
        lost = sum(x > LOST or not math.isfinite(x) for x in v)
        lines.append(
            f"| {name} | {statistics.median(v):.1f} | {sum(v) / len(v):.1f} | {min(v):.1f} | "
            f"{max(v):.1f} | {lost} / {len(v)} |"
        )
    if "ol_dpf" in table and "pretrained" in table:
        below = sum(table["ol_dpf"][s] < table["pretrained"][s] for s in seeds)
        lines.append(f"\n`ol_dpf` below `pretrained` on {below} of {len(seeds)} seeds.")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--seeds", type=int, nargs="+", default=list(range(10)))
    parser.add_argument("--steps", type=int, default=5000)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", default="docs/results/data/tracking_targets")
    parser.add_argument(
        "--default-only", action="store_true", help="the default configuration only (no control, no generic)"
    )
    parser.add_argument("overrides", nargs="*", help="hydra overrides for every run")
    args = parser.parse_args()
    refuse_moved_overrides(args.overrides)
    overrides = [f"steps={args.steps}", *args.overrides]
    jobs = [("default", [s], overrides) for s in args.seeds]
    if not args.default_only:
        jobs = [("generic", args.seeds, overrides), *jobs, *[("control", [s], overrides) for s in args.seeds]]
    table: dict[str, dict[int, float]] = {}
    with get_context("spawn").Pool(args.workers) as pool:
        for columns in pool.imap_unordered(_task, jobs):
            for name, values in columns.items():
                table.setdefault(name, {}).update(values)
    order = ["pretrained", "ol_dpf", "oracle", "control_pretrained"]
    order += sorted(n for n in table if n.startswith("generic_"))
    order += sorted(n for n in table if n not in order)
    table = {name: table[name] for name in order if name in table}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with (out / "seeds.csv").open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["seed", *table])
        for s in args.seeds:
            writer.writerow([s, *(f"{table[n].get(s, math.nan):.2f}" for n in table)])
    summary = _summary(table, args.seeds)
    (out / "summary.md").write_text(summary + "\n")
    print(summary)


if __name__ == "__main__":
    main()
