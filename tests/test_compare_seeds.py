"""``studies/compare_seeds.py``: the seed-by-seed counts the results pages quote.

The per-seed file is written by hand here, so every count below is checked against a figure
worked out from the rows themselves.
"""

from __future__ import annotations

import importlib.util
import re
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "studies" / "compare_seeds.py"

# setting, method, seed, pooled, final-1000
ROWS = [
    ("lgssm2", "optimal reference", 0, 0.5, 0.5),
    ("lgssm2", "optimal reference", 1, 0.5, 0.5),
    ("lgssm2", "optimal reference", 2, 0.5, 0.5),
    ("lgssm2", "pretrained", 0, 1.0, 1.0),
    ("lgssm2", "pretrained", 1, 2.0, 1.5),
    ("lgssm2", "pretrained", 2, 4000.0, 3.0),
    ("lgssm2", "ol_dpf", 0, 0.8, 1.2),
    ("lgssm2", "ol_dpf", 1, 2.0, 1.4),
    ("lgssm2", "ol_dpf", 2, 3.0, 2.0),
]


@pytest.fixture(scope="module")
def compare_seeds():
    spec = importlib.util.spec_from_file_location("compare_seeds", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _write(path: Path, rows) -> Path:
    lines = ["setting,method,seed,pooled_rmse,final_rmse"]
    lines += [",".join(str(v) for v in row) for row in rows]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_load_seeds_keys_every_row(compare_seeds, tmp_path):
    table = compare_seeds.load_seeds(_write(tmp_path / "seeds.csv", ROWS))
    assert set(table) == {("lgssm2", m) for m in ("optimal reference", "pretrained", "ol_dpf")}
    assert table[("lgssm2", "pretrained")][2] == (4000.0, 3.0)


def test_report_counts_match_the_rows(compare_seeds, tmp_path, capsys):
    compare_seeds.report(compare_seeds.load_seeds(_write(tmp_path / "seeds.csv", ROWS)), None, lost=3000)
    out = capsys.readouterr().out
    assert "optimal reference" not in out
    # pretrained: sorted pooled 1, 2, 4000; the lower median is 2; one seed above 3000.
    assert "pretrained: seeds 1.000 (best), 2.000 (median), 4000.000 (worst), pooled; 1 / 3 above 3000" in out
    pair = re.search(r"pretrained vs ol_dpf: (.*)", out).group(1)
    # pretrained is below ol_dpf pooled on no seed (1.0 > 0.8, tie, 4000 > 3) and final-1000 on
    # seed 0 only (1.0 < 1.2); gains ol_dpf - pretrained: -0.2, 0, -3997 (mean -1332.4); seed 1
    # ties pooled but not final-1000, so no seed is identical.
    gains = [0.8 - 1.0, 0.0, 3.0 - 4000.0]
    mean = sum(gains) / 3
    assert pair.startswith("below on 0 / 3 seeds pooled, 1 final-1000; ")
    assert f"paired gain {mean:.3f} ± " in pair
    assert f"(smallest {min(gains):.3f}); identical on 0" in pair


def test_against_compares_the_same_method_across_files(compare_seeds, tmp_path, capsys):
    first = compare_seeds.load_seeds(_write(tmp_path / "first.csv", ROWS))
    rerun_rows = [(s, m, seed, p * 0.5 if (m, seed) == ("ol_dpf", 2) else p, f) for s, m, seed, p, f in ROWS]
    rerun = compare_seeds.load_seeds(_write(tmp_path / "rerun.csv", rerun_rows))
    compare_seeds.report(rerun, first)
    out = capsys.readouterr().out
    assert "pretrained vs the other file's: below on 0 / 3 seeds pooled, 0 final-1000;" in out
    assert re.search(r"pretrained vs the other file's: .*identical on 3$", out, re.M)
    assert re.search(r"ol_dpf vs the other file's: below on 1 / 3 seeds pooled, .*identical on 2$", out, re.M)


def test_median_is_the_lower_one_of_an_even_count(compare_seeds):
    seeds = {0: (4.0, 0.0), 1: (1.0, 0.0), 2: (3.0, 0.0), 3: (2.0, 0.0)}
    assert "2.000 (median)" in compare_seeds._method_line(seeds, lost=None)


def test_lost_seeds_are_set_against_diverged_pre_trainings(compare_seeds, tmp_path, capsys):
    """pretrained loses seed 2 only (4000 > 3000); pre-training ends 215 x its lowest on seed 2,
    3 x on seed 1 and 1.1 x on seed 0: above 2 x on the 1 lost seed and on 1 of the 2 others."""
    ratios = {0: 1.1, 1: 3.0, 2: 215.0}
    lines = ["setting,method,seed,pooled_rmse,final_rmse,pretrain_last_over_lowest"]
    for setting, method, seed, pooled, final in ROWS:
        ratio = "" if method == "optimal reference" else ratios[seed]
        lines.append(f"{setting},{method},{seed},{pooled},{final},{ratio}")
    path = tmp_path / "seeds.csv"
    path.write_text("\n".join(lines) + "\n")
    assert compare_seeds.load_pretraining(path) == {"lgssm2": ratios}
    compare_seeds.report(
        compare_seeds.load_seeds(path), None, 3000, compare_seeds.load_pretraining(path), 2.0
    )
    out = capsys.readouterr().out
    assert "pretrained: seeds" in out
    expected = "pre-training ends above 2 x its lowest on 1 of the 1 lost seeds and on 1 of the 2 others"
    assert out.count(expected) == 1  # pretrained; ol_dpf loses none
    assert "on 0 of the 0 lost seeds and on 2 of the 3 others" in out
    assert compare_seeds.load_pretraining(_write(tmp_path / "old.csv", ROWS)) == {}


def test_elbo_pairs_count_the_seeds_where_the_first_method_is_higher(compare_seeds, tmp_path, capsys):
    """ELBO per window: pretrained -10, -12, -30 and ol_dpf -8, -15, -20 on seeds 0-2, so
    pretrained is above ol_dpf on seed 1 only; differences -2, 3, -10 (mean -3)."""
    elbos = {("pretrained", 0): -10.0, ("pretrained", 1): -12.0, ("pretrained", 2): -30.0}
    elbos |= {("ol_dpf", 0): -8.0, ("ol_dpf", 1): -15.0, ("ol_dpf", 2): -20.0}
    lines = ["setting,method,seed,pooled_rmse,final_rmse,pretrain_last_over_lowest,window_elbo"]
    for setting, method, seed, pooled, final in ROWS:
        lines.append(f"{setting},{method},{seed},{pooled},{final},,{elbos.get((method, seed), '')}")
    path = tmp_path / "seeds.csv"
    path.write_text("\n".join(lines) + "\n")
    elbo = compare_seeds.load_elbo(path)
    assert set(elbo) == {("lgssm2", "pretrained"), ("lgssm2", "ol_dpf")}, "the reference has none"
    compare_seeds.report(compare_seeds.load_seeds(path), None, elbo=elbo)
    out = capsys.readouterr().out
    spread = (((-2 + 3) ** 2 + (3 + 3) ** 2 + (-10 + 3) ** 2) / 2) ** 0.5
    assert f"window ELBO above on 1 / 3 seeds; paired difference -3.000 ± {spread:.3f}" in out
    assert "window ELBO: median -12.000" in out and "window ELBO: median -15.000" in out
    assert compare_seeds.load_elbo(_write(tmp_path / "old.csv", ROWS)) == {}


def test_join_adds_the_other_files_methods_under_their_label(compare_seeds, tmp_path, capsys):
    """A second run (ol_dpf 0.5 on every seed) joined as ``fast``: its reference is left out and
    its ``ol_dpf`` is compared with this file's methods seed by seed."""
    other_rows = [(s, m, seed, 0.5 if m == "ol_dpf" else p, f) for s, m, seed, p, f in ROWS]
    table = compare_seeds.joined(
        compare_seeds.load_seeds(_write(tmp_path / "base.csv", ROWS)),
        compare_seeds.load_seeds(_write(tmp_path / "other.csv", other_rows)),
        "fast",
    )
    assert ("lgssm2", "optimal reference (fast)") not in table
    assert table[("lgssm2", "ol_dpf (fast)")] == {0: (0.5, 1.2), 1: (0.5, 1.4), 2: (0.5, 2.0)}
    compare_seeds.report(table, None)
    out = capsys.readouterr().out
    # pretrained 1, 2, 4000 against 0.5 on every seed: below on none; gains -0.5, -1.5, -3999.5
    assert "pretrained vs ol_dpf (fast): below on 0 / 3 seeds pooled" in out
    assert f"paired gain {(-0.5 - 1.5 - 3999.5) / 3:.3f} ± " in out
    with pytest.raises(ValueError, match="names the table has already"):
        compare_seeds.joined(table, compare_seeds.load_seeds(tmp_path / "other.csv"), "fast")
