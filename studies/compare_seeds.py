"""Seed-by-seed comparisons from the per-seed files that ``benchmarks/reproduce.py`` writes.

    python studies/compare_seeds.py docs/results/data/seeds_paper_bootstrap_linear_zero.csv
    python studies/compare_seeds.py docs/results/data/seeds_paper_bootstrap_linear_zero.csv \\
        --against docs/results/data/seeds_paper_bootstrap_measurement.csv

For each setting of ``seeds_<variant>.csv`` and each pair of methods ``A``, ``B`` in the
file's order (the optimal reference left out), it prints on how many seeds ``A``'s pooled and
final-1000 RMSE are below ``B``'s, the paired gain ``B - A`` (mean ± std over seeds, and its
smallest value) and on how many seeds both figures are identical (a rerun against its first
run), and each method's best, median (the lower one, as the tables print) and worst seed; with
``--lost X``, also how many of its seeds score above ``X`` pooled (the tracking sections'
"lost" seeds use 3,000), and, where the file has each seed's last / lowest pre-training loss,
how many of the lost and of the other seeds had a pre-training that ends above ``--diverged``
times its lowest. Where the file has each seed's mean online ELBO per window, each method gets
the (lower) median of its seeds' ELBOs and each pair a line saying on how many seeds ``A``'s ELBO is
above ``B``'s and the paired difference ``A - B``. With ``--against OTHER`` it also prints, for
each method found in both files, the same comparison of this file's seeds with the other
file's, seed by seed. ``--join OTHER LABEL`` (repeatable) adds the other file's methods, named
``<method> (LABEL)`` (its reference rows left out), as if they had run beside this file's: a run
of other options on the same seeds and CPU can be set against this one method by method:

    python studies/compare_seeds.py docs/results/data/seeds_paper_noshift_replay_base.csv \
        --join docs/results/data/seeds_paper_noshift_replay.csv "study.replay.weight=1"
"""

from __future__ import annotations

import argparse
import csv
import statistics
from collections import defaultdict
from itertools import combinations
from pathlib import Path

REFERENCE = "optimal reference"

# (setting, method) -> seed -> (pooled, final-1000)
SeedTable = dict[tuple[str, str], dict[int, tuple[float, float]]]


def load_seeds(path: Path) -> SeedTable:
    """Read a ``seeds_<variant>.csv``; the optimal reference's rows are kept too."""
    table: SeedTable = defaultdict(dict)
    with path.open(newline="") as f:
        for row in csv.DictReader(f):
            key = (row["setting"], row["method"])
            table[key][int(row["seed"])] = (float(row["pooled_rmse"]), float(row["final_rmse"]))
    return dict(table)


def load_pretraining(path: Path) -> dict[str, dict[int, float]]:
    """Each setting's seeds' last / lowest pre-training loss (empty where the file has none)."""
    ratios: dict[str, dict[int, float]] = defaultdict(dict)
    with path.open(newline="") as f:
        for row in csv.DictReader(f):
            if row.get("pretrain_last_over_lowest"):
                ratios[row["setting"]][int(row["seed"])] = float(row["pretrain_last_over_lowest"])
    return dict(ratios)


def load_elbo(path: Path) -> dict[tuple[str, str], dict[int, float]]:
    """Each (setting, method)'s seeds' mean online ELBO per window (where the file has it)."""
    elbo: dict[tuple[str, str], dict[int, float]] = defaultdict(dict)
    with path.open(newline="") as f:
        for row in csv.DictReader(f):
            if row.get("window_elbo"):
                elbo[(row["setting"], row["method"])][int(row["seed"])] = float(row["window_elbo"])
    return dict(elbo)


def joined(table: dict, other: dict, label: str) -> dict:
    """``table`` with ``other``'s (setting, method) entries added as ``(setting, "<method> (label)")``,
    the optimal reference's left out; works for :func:`load_seeds` and :func:`load_elbo` tables."""
    added = {
        (setting, f"{method} ({label})"): v for (setting, method), v in other.items() if method != REFERENCE
    }
    clash = added.keys() & table.keys()
    if clash:
        raise ValueError(f"--join label {label!r} gives names the table has already: {sorted(clash)}")
    return {**table, **added}


def _elbo_line(a: dict[int, float], b: dict[int, float]) -> str:
    seeds = sorted(a.keys() & b.keys())
    difference = [a[s] - b[s] for s in seeds]
    spread = statistics.stdev(difference) if len(difference) > 1 else 0.0
    return (
        f"window ELBO above on {sum(d > 0 for d in difference)} / {len(seeds)} seeds; "
        f"paired difference {statistics.mean(difference):.3f} ± {spread:.3f}"
    )


def _diverged_line(
    seeds: dict[int, tuple[float, float]], ratios: dict[int, float], lost: float, diverged: float
) -> str:
    lost_seeds = [s for s, v in seeds.items() if v[0] > lost]
    others = [s for s in seeds if s not in lost_seeds]
    on_lost = sum(ratios[s] > diverged for s in lost_seeds)
    on_others = sum(ratios[s] > diverged for s in others)
    return (
        f"pre-training ends above {diverged:g} x its lowest on {on_lost} of the {len(lost_seeds)} lost "
        f"seeds and on {on_others} of the {len(others)} others"
    )


def _methods(table: SeedTable) -> dict[str, list[str]]:
    methods: dict[str, list[str]] = defaultdict(list)
    for setting, method in table:
        if method != REFERENCE:
            methods[setting].append(method)
    return methods


def _pair_line(a: dict[int, tuple[float, float]], b: dict[int, tuple[float, float]]) -> str:
    seeds = sorted(a.keys() & b.keys())
    pooled = sum(a[s][0] < b[s][0] for s in seeds)
    final = sum(a[s][1] < b[s][1] for s in seeds)
    same = sum(a[s] == b[s] for s in seeds)
    gain = [b[s][0] - a[s][0] for s in seeds]
    spread = statistics.stdev(gain) if len(gain) > 1 else 0.0
    return (
        f"below on {pooled} / {len(seeds)} seeds pooled, {final} final-1000; "
        f"paired gain {statistics.mean(gain):.3f} ± {spread:.3f} (smallest {min(gain):.3f}); "
        f"identical on {same}"
    )


def _method_line(seeds: dict[int, tuple[float, float]], lost: float | None) -> str:
    pooled = sorted(v[0] for v in seeds.values())
    line = (
        f"seeds {pooled[0]:.3f} (best), {statistics.median_low(pooled):.3f} (median), "
        f"{pooled[-1]:.3f} (worst), pooled"
    )
    if lost is not None:
        line += f"; {sum(v > lost for v in pooled)} / {len(pooled)} above {lost:g}"
    return line


def report(
    table: SeedTable,
    against: SeedTable | None,
    lost: float | None = None,
    pretraining: dict[str, dict[int, float]] | None = None,
    diverged: float = 2.0,
    elbo: dict[tuple[str, str], dict[int, float]] | None = None,
) -> None:
    elbo = elbo or {}
    for setting, methods in _methods(table).items():
        print(f"{setting}:")
        ratios = (pretraining or {}).get(setting)
        for method in methods:
            print(f"  {method}: {_method_line(table[(setting, method)], lost)}")
            if (setting, method) in elbo:
                print(
                    f"    window ELBO: median {statistics.median_low(elbo[(setting, method)].values()):.3f}"
                )
            if lost is not None and ratios:
                print(f"    {_diverged_line(table[(setting, method)], ratios, lost, diverged)}")
        for a, b in combinations(methods, 2):
            print(f"  {a} vs {b}: {_pair_line(table[(setting, a)], table[(setting, b)])}")
            if (setting, a) in elbo and (setting, b) in elbo:
                print(f"    {_elbo_line(elbo[(setting, a)], elbo[(setting, b)])}")
        for method in methods if against is not None else []:
            other = against.get((setting, method))
            if other is not None:
                print(f"  {method} vs the other file's: {_pair_line(table[(setting, method)], other)}")


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("seeds", type=Path, help="a seeds_<variant>.csv")
    parser.add_argument("--against", type=Path, help="a second seeds file to compare method by method")
    parser.add_argument(
        "--join",
        nargs=2,
        action="append",
        default=[],
        metavar=("OTHER", "LABEL"),
        help="add another seeds file's methods as '<method> (LABEL)'",
    )
    parser.add_argument("--lost", type=float, help="also count each method's seeds above this pooled RMSE")
    parser.add_argument(
        "--diverged", type=float, default=2.0, help="a diverged pre-training ends above this x its lowest"
    )
    args = parser.parse_args()
    against = load_seeds(args.against) if args.against else None
    table, elbo = load_seeds(args.seeds), load_elbo(args.seeds)
    for other, label in args.join:
        table = joined(table, load_seeds(Path(other)), label)
        elbo = joined(elbo, load_elbo(Path(other)), label)
    report(table, against, args.lost, load_pretraining(args.seeds), args.diverged, elbo)


if __name__ == "__main__":
    main()
