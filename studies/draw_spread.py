"""Is online learning worse than the frozen filter on a seed beyond the filter's own Monte Carlo error?

    python studies/do_no_harm.py --vectorised --settings shift --out OUT_D setup=turn_state \\
        gate.enabled=false experiment.online_turn=7.5 draw_seed=D "methods=[pretrained,ol_dpf]"
    python studies/draw_spread.py RUN_1/seeds.csv RUN_2/seeds.csv ...

Each ``seeds.csv`` (from :mod:`studies.do_no_harm`) holds one draw of the filters' randomness
(``runtime.draw_seed``) on the same streams and the same pre-training. Per seed the study prints each
draw's pooled RMSE of ``pretrained`` and ``ol_dpf``, the frozen filter's own spread between
draws (largest over smallest), the ratio of the methods' means over the draws, and the
difference of the mean log RMSE with its standard error (the draws independent within and
between methods). A seed counts as worse (better) when the difference lies more than two
standard errors above (below) zero.
"""

from __future__ import annotations

import argparse
import csv
import math
import statistics
from pathlib import Path

METHODS = ("pretrained", "ol_dpf")


def read_draw(path: Path, setting: str) -> dict[tuple[int, str], float]:
    """``{(seed, method): pooled RMSE}`` of one run's ``seeds.csv`` for ``setting``."""
    with path.open() as handle:
        rows = [r for r in csv.DictReader(handle) if r["setting"] == setting and r["row"] in METHODS]
    return {(int(r["seed"]), r["row"]): float(r["rmse"]) for r in rows}


def compare(pretrained: list[float], learned: list[float]) -> tuple[float, float]:
    """The difference of mean log RMSE (learned minus frozen) and its standard error.

    >>> difference, error = compare([50.0, 50.0], [40.0, 40.0])
    >>> round(difference, 3), error
    (-0.223, 0.0)
    """
    log_frozen, log_learned = [math.log(v) for v in pretrained], [math.log(v) for v in learned]
    difference = statistics.mean(log_learned) - statistics.mean(log_frozen)
    variance = statistics.variance(log_frozen) / len(log_frozen) + statistics.variance(log_learned) / len(
        log_learned
    )
    return difference, math.sqrt(variance)


def _each(values: list[float]) -> str:
    return " / ".join(f"{v:.1f}" for v in values)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path, help="seeds.csv of each draw (two at least)")
    parser.add_argument("--setting", default="shift")
    args = parser.parse_args()
    draws = [read_draw(path, args.setting) for path in args.runs]
    seeds = sorted({seed for seed, _ in draws[0]})
    print("| seed | `pretrained`, each draw | `ol_dpf`, each draw | frozen spread (max / min) "
          "| ratio of means | log difference +- se |")
    print("| --- | --- | --- | --- | --- | --- |")
    verdicts = []
    for seed in seeds:
        frozen = [draw[(seed, "pretrained")] for draw in draws]
        learned = [draw[(seed, "ol_dpf")] for draw in draws]
        difference, error = compare(frozen, learned)
        verdict = "within noise"
        if abs(difference) > 2 * error:
            verdict = "worse" if difference > 0 else "better"
        verdicts.append(verdict)
        print(
            f"| {seed} | {_each(frozen)} | {_each(learned)} "
            f"| {max(frozen) / min(frozen):.2f} | {statistics.mean(learned) / statistics.mean(frozen):.2f} "
            f"| {difference:+.3f} +- {error:.3f} ({verdict}) |"
        )
    print(
        f"\n{len(draws)} draws; `ol_dpf` better beyond two standard errors on {verdicts.count('better')} "
        f"of {len(seeds)} seeds, worse on {verdicts.count('worse')}"
    )


if __name__ == "__main__":
    main()
