"""The real-data example (``examples/nile_local_level.py``) in its short form, against exact references:
the Kalman filter (and statsmodels' on the same model), the offline MLE, and online learning that
ends near it."""

from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path

import pytest
import torch

statsmodels = pytest.importorskip(
    "statsmodels", reason="the Nile series ships with statsmodels: pip install -e '.[examples]'"
)
from statsmodels.tsa.statespace.structural import UnobservedComponents  # noqa: E402

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "nile_local_level.py"


def _load_example():
    """The example as a module (``examples/`` is not a package; its dataclasses need it registered)."""
    spec = importlib.util.spec_from_file_location("nile_local_level", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


nile = _load_example()


@pytest.fixture(scope="module")
def short_run() -> nile.Results:
    """The example's short form, run once (about 8 s on one thread)."""
    return nile.main(quick=True)


@pytest.mark.parametrize(("q", "r"), [(1448.0, 15128.0), (150.0, 1500.0), (14000.0, 150000.0)])
def test_the_exact_log_likelihood_is_statsmodels(q: float, r: float) -> None:
    flow = nile.load_nile()
    peer = nile.statsmodels_log_likelihood(flow, q, r)
    assert nile.exact_log_likelihood(flow, q, r) == pytest.approx(peer, abs=1e-8)


def test_the_mle_is_a_stationary_point_near_the_diffuse_one(short_run) -> None:
    flow = nile.load_nile()
    log_q = torch.tensor(math.log(short_run.q_mle), dtype=torch.float64, requires_grad=True)
    log_r = torch.tensor(math.log(short_run.r_mle), dtype=torch.float64, requires_grad=True)
    gradient = torch.autograd.grad(nile.kalman_log_likelihood(flow, log_q, log_r), [log_q, log_r])
    assert max(abs(g.item()) for g in gradient) < 1e-5
    # statsmodels' fit with a diffuse initial level (q 1479, r 15078): the vague prior
    # N(1000, 300^2) moves the MLE by 2% and 0.3%.
    fit = UnobservedComponents(flow, "llevel").fit(disp=False)
    r_diffuse, q_diffuse = fit.params
    assert abs(math.log(short_run.q_mle / q_diffuse)) < 0.05
    assert abs(math.log(short_run.r_mle / r_diffuse)) < 0.02


def test_the_particle_log_likelihood_is_the_exact_one_within_monte_carlo_error(short_run) -> None:
    # 20 runs of N = 1000 at the MLE, seeds 0-5 measured: the mean differs from the exact value
    # by -0.09 to +0.07 nats (standard error 0.05-0.08, the log-estimate's bias -var/2 about
    # -0.05), the runs' sd is 0.24-0.35. A bias of 0.3 is four standard errors.
    estimates = short_run.particle_estimates
    assert estimates.shape == (20,)
    assert abs(estimates.mean().item() - short_run.best) < 0.3
    assert 0.15 < estimates.std().item() < 0.6


def test_the_exact_windowed_gradient_halves_the_state_noise_for_windows_of_10(short_run) -> None:
    fixed_points = {row.window_length: row for row in short_run.rows if math.isnan(row.start)}
    # Deterministic (Kalman, no Monte Carlo): q at 0.485x and r at 1.100x the MLE for L = 10,
    # 1.035x and 0.998x for L = 50.
    assert fixed_points[10].q_ratio == pytest.approx(0.485, abs=0.002)
    assert fixed_points[10].r_ratio == pytest.approx(1.100, abs=0.002)
    assert fixed_points[50].q_ratio == pytest.approx(1.035, abs=0.002)
    assert fixed_points[50].gap < 0.01


def test_short_online_learning_ends_near_the_maximum_from_both_starts(short_run) -> None:
    flow = nile.load_nile()
    learned = [row for row in short_run.rows if not math.isnan(row.start)]
    assert sorted(row.start for row in learned) == [0.1, 10.0]
    for row in learned:
        start_gap = short_run.best - nile.exact_log_likelihood(
            flow, row.start * short_run.q_mle, row.start * short_run.r_mle
        )
        # The starts are 332 (0.1x) and 70 (10x) nats below the maximum; seeds 0-3 end 0.06 to
        # 0.29 nats below it, with r within 15% of the MLE's and q within 0.53x-1.27x.
        assert start_gap > 60
        assert row.gap < 1.0
        assert 0.8 < row.r_ratio < 1.3 and 0.3 < row.q_ratio < 3.0
