"""The label curve: pooled RMSE against the fraction p of labelled steps (method ``semi``).

For each setting and each p in ``--fractions`` the seeds run as one job: p = 0 runs the
frozen filter, ``ol_dpf`` (which ``semi`` with no label is, to the bit) and the oracle; every
other p runs ``semi`` with ``online.labels.fraction=p`` (p = 1: the oracle's labels with the ELBO
added). Beside them, on the same streams: the optimal reference (the Kalman filter for the
LGSSM, the true-model bootstrap filter with N = 10,000 for tracking) and the constants.
Settings: ``tracking`` (the main job's default, one job a seed; the same streams as
``tracking_generic``, whose true-model reference is not run twice), ``tracking_generic`` (the
paper's NF-DPF, seeds vectorised), ``lgssm2`` and ``lgssm10`` (the ``paper`` variant, generic
NF-DPF, seeds vectorised). Writes ``curve.csv`` (setting, row, p, median and mean over seeds),
``seeds.csv``, ``summary.md`` and ``curve.png`` into ``--out``.

    python benchmarks/label_curve.py                                  # 10 seeds, about an hour
    python benchmarks/label_curve.py --settings lgssm2 --seeds 0 1 --steps 500 --out /tmp/curve

Without p = 0 in ``--fractions`` only ``semi`` runs (the frozen filter, ``ol_dpf``, the oracle and
the references come from a run with p = 0 on the same seeds, e.g. the committed curve).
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
#: Per setting: config name, overrides, whether the seeds run as one vectorised job, references.
SETTINGS = {
    "tracking": ("online_tracking", [], False, []),  # same streams as tracking_generic: its reference serves
    "tracking_generic": (
        "online_tracking",
        ["setup=generic"],
        True,
        [{"particles": 10000, "noise_inflation": 10.0}],
    ),
    "lgssm2": ("online_lgssm", ["experiment.d=2", "experiment.variant=paper"], True, None),
    "lgssm10": ("online_lgssm", ["experiment.d=10", "experiment.variant=paper"], True, None),
}


def _config(setting: str, overrides: list[str]):
    name, fixed, _, _ = SETTINGS[setting]
    with initialize_config_dir(config_dir=CONFIGS, version_base="1.3"):
        return compose(name, overrides=["logger=none", "runtime.progress=false", *fixed, *overrides])


def _seed_overrides(setting: str, seeds: list[int]) -> list[str]:
    return [f"seeds={seeds}"] if SETTINGS[setting][2] else [f"seed={seeds[0]}"]


def _task(job: tuple[str, list[int], float, list[str]]) -> list[tuple[str, str, float, int, float]]:
    """One run: ``(setting, seeds, p, overrides)``; rows ``(setting, row, p, seed, pooled RMSE)``."""
    setting, seeds, fraction, overrides = job
    if fraction == 0.0:
        methods = ["methods=[pretrained,ol_dpf,oracle]"]
    else:
        methods = ["methods=[semi]", f"online.labels.fraction={fraction}"]
    cfg = _config(setting, [*_seed_overrides(setting, seeds), *methods, *overrides])
    configure_cpu(cfg.runtime.threads, cfg.runtime.flush_denormal, cfg.runtime.network_kernels)
    torch.manual_seed(seeds[0])
    rows = []
    for method, result in run_experiment(cfg).items():
        values = per_seed_rmse(result["errors"]) if "errors" in result else [math.nan] * len(seeds)
        rows += [(setting, method, fraction, s, v) for s, v in zip(seeds, values, strict=True)]
    if fraction == 0.0:  # the baselines do not depend on p: listed under p = 0
        references = SETTINGS[setting][3]
        if references is not None:
            cfg.baselines.references = references
        for name, summary in run_baselines(cfg, seeds).items():
            rows += [(setting, name, 0.0, s, v) for s, v in zip(seeds, summary["rmse_per_seed"], strict=True)]
    return rows


def _jobs(args: argparse.Namespace) -> list[tuple[str, list[int], float, list[str]]]:
    overrides = [f"steps={args.steps}", *args.overrides]
    jobs = []
    for setting in args.settings:
        groups = [args.seeds] if SETTINGS[setting][2] else [[s] for s in args.seeds]
        jobs += [(setting, group, p, overrides) for p in args.fractions for group in groups]
    return jobs


def _curve(rows: list[tuple[str, str, float, int, float]]) -> list[dict]:
    grouped: dict[tuple[str, str, float], list[float]] = {}
    for setting, row, fraction, _, value in rows:
        grouped.setdefault((setting, row, fraction), []).append(value)
    return [
        {
            "setting": s,
            "row": r,
            "p": p,
            "median": statistics.median(v),
            "mean": sum(v) / len(v),
            "seeds": len(v),
        }
        for (s, r, p), v in sorted(grouped.items(), key=lambda item: (item[0][0], item[0][1], item[0][2]))
    ]


def _summary(curve: list[dict], fractions: list[float]) -> str:
    lines = []
    for setting in dict.fromkeys(c["setting"] for c in curve):
        cells = {(c["row"], c["p"]): c for c in curve if c["setting"] == setting}
        semi = [cells.get(("ol_dpf" if p == 0 else "semi", p)) for p in fractions]
        lines += [f"### {setting}", "", "| p | " + " | ".join(f"{p:g}" for p in fractions) + " |"]
        lines.append("| --- |" + " --- |" * len(fractions))
        lines.append("| semi (p = 0: ol_dpf), median seed | " + " | ".join(_cell(c) for c in semi) + " |")
        for row, c in sorted(
            ((r, c) for (r, _), c in cells.items() if r not in ("ol_dpf", "semi")), key=_first
        ):
            lines.append(f"| {row} | {_cell(c)} |" + " |" * (len(fractions) - 1))
        lines.append("")
    return "\n".join(lines)


def _first(pair: tuple) -> str:
    return pair[0]


def _cell(c: dict | None) -> str:
    return "" if c is None else f"{c['median']:,.3g}"


def _plot(curve: list[dict], fractions: list[float], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    settings = list(dict.fromkeys(c["setting"] for c in curve))
    fig, axes = plt.subplots(1, len(settings), figsize=(4.2 * len(settings), 3.6), squeeze=False)
    smallest = min(p for p in fractions if p > 0)
    positions = [max(p, smallest / 3) for p in fractions]  # p = 0 drawn left of the smallest p
    for ax, setting in zip(axes[0], settings, strict=True):
        cells = {(c["row"], c["p"]): c["median"] for c in curve if c["setting"] == setting}
        ys = [cells.get(("ol_dpf" if p == 0 else "semi", p), math.nan) for p in fractions]
        ax.plot(positions, ys, "o-", label="semi (p = 0: ol_dpf)")
        for row, style in [("pretrained", "--"), ("oracle", ":")]:
            if (row, 0.0) in cells:
                ax.axhline(cells[row, 0.0], linestyle=style, color="grey", label=row)
        constants = [v for (row, _), v in cells.items() if row.startswith("constant")]
        if constants:
            best = min(constants)
            ax.axhline(best, linestyle="-.", color="tab:red", label="best constant (* unattainable)")
        optimal = [v for (row, _), v in cells.items() if row.startswith(("reference", "optimal", "kalman"))]
        if optimal:
            ax.axhline(min(optimal), color="black", linewidth=0.8, label="optimal reference")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_title(setting)
        ax.set_xlabel("fraction of labelled steps p (p = 0 at the left)")
        ax.set_ylabel("pooled RMSE, median seed")
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--settings", nargs="+", default=list(SETTINGS), choices=list(SETTINGS))
    parser.add_argument("--fractions", type=float, nargs="+", default=[0.0, 0.001, 0.01, 0.1, 1.0])
    parser.add_argument("--seeds", type=int, nargs="+", default=list(range(10)))
    parser.add_argument("--steps", type=int, default=5000)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", default="docs/results/data/label_curve")
    parser.add_argument("overrides", nargs="*", help="hydra overrides for every run")
    args = parser.parse_args()
    refuse_moved_overrides(args.overrides)
    if not any(p > 0 for p in args.fractions):
        raise SystemExit("--fractions: expected at least one p > 0")
    args.fractions = sorted(args.fractions)
    rows: list[tuple[str, str, float, int, float]] = []
    with get_context("spawn").Pool(args.workers) as pool:
        for result in pool.imap_unordered(_task, _jobs(args)):
            rows += result
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with (out / "seeds.csv").open("w", newline="") as handle:
        csv.writer(handle).writerows([("setting", "row", "p", "seed", "rmse"), *rows])
    curve = _curve(rows)
    with (out / "curve.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(curve[0]))
        writer.writeheader()
        writer.writerows(curve)
    summary = _summary(curve, args.fractions)
    (out / "summary.md").write_text(summary + "\n")
    _plot(curve, args.fractions, out / "curve.png")
    print(summary)


if __name__ == "__main__":
    main()
