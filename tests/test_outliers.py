"""Faults in the observations and in the model: outliers, impossible observations, NaN parameters.

(a) Linear Gaussian model: one observation 100 sigma off (sigma the emission noise std).
    The bootstrap filter with the true model keeps finite, normalised weights, its ESS
    collapses at the outlier and is back within five steps, and its estimate is back at the
    exact (Kalman) posterior; in float32 an outlier so large that every log-likelihood
    overflows to -inf trips the 'degenerate' path. A briefly pre-trained NF-DPF stays finite
    and keeps learning online over the contaminated stream.
(b) Tracking: RSS values 30 dB off and bearings at and across +-pi, for the known-model
    bootstrap filter (``bootstrap_tracking_filter``, code variant, process noise inflated 100
    times, N = 1000) and for the NF-DPF of ``experiments.make_filter``.
(c) An observation no particle can explain (a measurement with bounded support): the step
    is flagged 'degenerate', its log-evidence is -inf, the weights are reset to uniform, and
    the filter carries on as if the observation were missing.
(d) The ``NonFiniteError`` guard of ``OnlineLearner`` names the window and the quantity, the
    failing update is not applied, and a checkpointed run resumes past the fault.
(e) Faults around the loop: a crash half-way through a checkpoint write leaves the previous
    checkpoint usable; a wandb that cannot start falls back to CSV and the run goes on.

Seeded and single-threaded. Rerun with::

    .venv/bin/pytest tests/test_outliers.py -q -p no:cacheprovider
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from oldpf_td import checkpoints, optim
from oldpf_td.checkpoints import read_checkpoint
from oldpf_td.data.kalman import kalman_filter
from oldpf_td.data.lgssm import lgssm_params, simulate_lgssm
from oldpf_td.experiments.config_schema import FilterConfig, TrackingExperimentConfig
from oldpf_td.experiments.filters_from_config import make_filter
from oldpf_td.experiments.registry import make_data
from oldpf_td.experiments.tasks.tracking.models import TrackingMeasurement, bootstrap_tracking_filter
from oldpf_td.experiments.tasks.tracking.simulator import (
    initial_state,
    measurement_function,
    simulate_tracking,
    tracking_params,
)
from oldpf_td.modules.filter import ParticleFilter, build_filter
from oldpf_td.modules.linear_gaussian import LGSSMParams, known_linear_gaussian
from oldpf_td.modules.nfdpf import nf_dpf
from oldpf_td.modules.priors import GaussianPrior
from oldpf_td.offline import pretrain
from oldpf_td.online import OnlineLearner, Recording
from oldpf_td.optim import NonFiniteError, make_optimizer

F64 = torch.float64


def _window(observation: torch.Tensor) -> TensorDict:
    return TensorDict({"observation": observation}, batch_size=observation.shape[:2])


def _assert_finite(outputs: TensorDict, particles: TensorDict, keys=("estimate", "ess", "log_evidence")):
    for key in keys:
        assert torch.isfinite(outputs[key]).all(), (key, outputs[key])
    assert torch.isfinite(particles["x"]).all()
    log_weight = particles["log_weight"]
    assert torch.isfinite(log_weight).all()
    tol = 1e-4 if log_weight.dtype == torch.float32 else 1e-9
    assert torch.allclose(torch.logsumexp(log_weight, -1), torch.zeros(()).to(log_weight), atol=tol)


# --- (a) linear Gaussian model -------------------------------------------------------------------

D = 2
OBS_VAR = 0.5
SIGMA = OBS_VAR**0.5
B, T, T0, N = 8, 40, 20, 500


def _lgssm(dtype: torch.dtype = F64) -> LGSSMParams:
    """``A = 0.8 I``, ``Q = 0.5 I``, ``C = I``, ``R = 0.5 I``: the bootstrap filter keeps about
    40 % of its weight (ESS / N about 0.4 per step), so a collapse and a recovery are visible.
    (The experiment's ``code`` LGSSM, ``C = 10 I`` with ``R = 0.32 I``, runs at ESS of 1-4 out of
    500 on every step, so there is nothing to recover to.)"""
    eye = torch.eye(D, dtype=dtype)
    return LGSSMParams(0.8 * eye, 0.5 * eye, eye, OBS_VAR * eye, torch.zeros(D, dtype=dtype), eye.clone())


def _lgssm_filter(params: LGSSMParams, num_particles: int, ess_threshold: float, measurement=None):
    dynamics, known, prior = known_linear_gaussian(params)
    pf = build_filter(
        dynamics=dynamics,
        measurement=known if measurement is None else measurement,
        prior=prior,
        num_particles=num_particles,
        ess_threshold=ess_threshold,
    )
    return pf.to(params.dtype)


def _contaminated(params: LGSSMParams, seed: int, size: float) -> tuple[TensorDict, torch.Tensor]:
    stream = simulate_lgssm(params, B, T, generator=torch.Generator().manual_seed(seed))
    observation = stream["observation"].clone()
    observation[:, T0, 0] += size * SIGMA
    return stream, observation


def _z_to_kalman(params: LGSSMParams, estimate: torch.Tensor, observation: torch.Tensor) -> torch.Tensor:
    """``max_k |x_hat - m_KF| / sd_KF`` per stream and step, ``(B, T)``."""
    kf = kalman_filter(params.to(dtype=F64), observation.to(F64))
    sd = kf.covs.diagonal(dim1=-2, dim2=-1).sqrt()
    return ((estimate.to(F64) - kf.means) / sd).abs().amax(-1)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("ess_threshold", [1.0, 0.5])
@pytest.mark.parametrize("seed", [0, 1])
def test_lgssm_100_sigma_outlier_bootstrap_recovers(seed: int, ess_threshold: float, dtype) -> None:
    """Measured (seeds 0-5, both dtypes and thresholds): mean ESS/N 0.32-0.41 before the
    outlier, under 0.003 at it, 0.30-0.50 five steps later; the estimate is 68-74 posterior
    standard deviations from the Kalman mean at the outlier and at most 1.0 five steps later."""
    params = _lgssm(dtype)
    torch.manual_seed(seed)
    pf = _lgssm_filter(params, N, ess_threshold)
    _, observation = _contaminated(params, seed, 100.0)
    outputs, particles = pf.filter(_window(observation))
    _assert_finite(outputs, particles)
    assert not outputs["degenerate"].any()  # log-likelihoods of about -5,000: small, not -inf
    ess = outputs["ess"] / N
    baseline = ess[:, 5:T0].mean().item()
    assert baseline > 0.25
    assert ess[:, T0].mean() < 0.05  # the outlier bites ...
    assert ess[:, T0 + 5].mean() > 0.5 * baseline  # ... and five steps later the ESS is back
    z = _z_to_kalman(params, outputs["estimate"], observation)
    assert z[:, T0].amin() > 10  # at the outlier itself the bootstrap proposal cannot follow
    assert z[:, T0 + 5].amax() < 3  # five steps later the estimate is back at the exact posterior


def test_lgssm_outlier_without_resampling_stays_finite() -> None:
    """ESS threshold 0 (never resample): no recovery to expect, but nothing non-finite."""
    params = _lgssm()
    torch.manual_seed(0)
    pf = _lgssm_filter(params, N, 0.0)
    _, observation = _contaminated(params, 0, 100.0)
    outputs, particles = pf.filter(_window(observation))
    _assert_finite(outputs, particles)
    assert not outputs["resampled"].any() and not outputs["degenerate"].any()


@pytest.mark.parametrize("ess_threshold", [1.0, 0.5, 0.0])
def test_lgssm_overflowing_outlier_float32_is_degenerate_not_nan(ess_threshold: float) -> None:
    """1e20 sigma in float32: the squared residual overflows, every log-likelihood is -inf."""
    params = _lgssm(torch.float32)
    torch.manual_seed(0)
    pf = _lgssm_filter(params, N, ess_threshold)
    _, observation = _contaminated(params, 0, 1e20)
    assert torch.isfinite(observation).all()
    before, particles = pf.filter(_window(observation[:, : T0 + 1]))  # up to and including the outlier
    degenerate = before["degenerate"]
    assert degenerate[:, T0].all() and not degenerate[:, :T0].any()
    assert torch.isneginf(before["log_evidence"][:, T0]).all()
    assert torch.isfinite(before["log_evidence"][:, :T0]).all()
    assert torch.isfinite(before["estimate"]).all() and torch.isfinite(before["ess"]).all()
    assert torch.allclose(before["ess"][:, T0], torch.full((B,), float(N)))
    assert torch.allclose(particles["log_weight"], torch.full((B, N), -math.log(N)))
    after, particles = pf.filter(_window(observation[:, T0 + 1 :]), particles)
    _assert_finite(after, particles)
    assert not after["degenerate"].any()


def _pretrained_nf_dpf(params: LGSSMParams, seed: int = 0) -> ParticleFilter:
    torch.manual_seed(seed)
    pf = nf_dpf(D, D, GaussianPrior(torch.zeros(D), torch.eye(D)), num_particles=100, hidden=(16,))
    train = simulate_lgssm(
        params.to(dtype=torch.float32), 40, 20, generator=torch.Generator().manual_seed(99)
    )
    pretrain(pf, train, make_optimizer(pf.parameters(), lr=0.01), epochs=2, batch_size=10)
    return pf


def test_lgssm_outlier_nf_dpf_stays_finite_and_keeps_learning() -> None:
    params = _lgssm(torch.float32)
    pf = _pretrained_nf_dpf(params)
    stream, observation = _contaminated(params, 0, 100.0)
    torch.manual_seed(1)
    with torch.no_grad():
        outputs, particles = pf.filter(_window(observation))
    _assert_finite(outputs, particles)
    assert not outputs["degenerate"].any()
    contaminated = stream.clone()
    contaminated["observation"] = observation
    result = OnlineLearner(pf, "ol_dpf", make_optimizer(pf.parameters(), lr=0.005), window_length=10).run(
        contaminated
    )
    assert len(result.metrics) == T // 10
    for metrics in result.metrics:
        assert all(math.isfinite(v) for v in metrics.values()), metrics
    assert all(torch.isfinite(p).all() for p in pf.parameters())


# --- (b) tracking --------------------------------------------------------------------------------

TB, TT, TT0 = 16, 60, 30
TN = 1000


def _tight_prior(params) -> GaussianPrior:
    """Particles around the known initial state (10 m, 1 m/s, 1e-3 rad/s).

    With the paper's prior (the pre-training states' box) the known-model filter did not lock
    on to the target within 80 steps in 2 of the 3 seeds tried, so there was no tracking to
    disturb; starting from the known initial state it locks on at once.
    """
    x0 = initial_state(params, 1)[0]
    return GaussianPrior(x0, torch.diag(torch.tensor([10.0, 10.0, 1.0, 1.0, 1e-3])) ** 2)


def _known_tracker(params, seed: int = 0) -> ParticleFilter:
    torch.manual_seed(seed)
    return bootstrap_tracking_filter(params, TN, _tight_prior(params), noise_inflation=100.0)


def _position_error(outputs: TensorDict, stream: TensorDict) -> torch.Tensor:
    return (outputs["estimate"][..., :2] - stream["state"][..., :2]).norm(dim=-1)


@pytest.mark.parametrize("shift_db", [30.0, -30.0])
def test_tracking_rss_30_db_off_known_model_recovers(shift_db: float) -> None:
    """Measured over filter seeds 0-9 (this test runs seed 0): mean ESS/N 0.35 before the
    outlier, 0.001 at it, 0.19-0.38 five steps later (seed 0: 0.32 and 0.33); 13-16 (+30 dB)
    and 14-16 (-30 dB) of the 16 streams are back within 150 m (median error over the last
    20 steps; seed 0: 14 and 15), the others are off by 200 m to 1 km."""
    params = tracking_params("online")
    stream = simulate_tracking(params, TB, TT, generator=torch.Generator().manual_seed(1))
    observation = stream["observation"].clone()
    observation[:, TT0, 0] += shift_db
    pf = _known_tracker(params)
    outputs, particles = pf.filter(_window(observation))
    _assert_finite(outputs, particles)
    assert not outputs["degenerate"].any()
    ess = outputs["ess"] / TN
    baseline = ess[:, 10:TT0].mean()
    assert baseline > 0.2
    assert ess[:, TT0].mean() < 0.05
    assert ess[:, TT0 + 5].mean() > 0.35 * baseline
    error = _position_error(outputs, stream)
    assert error[:, 10:TT0].median() < 100
    back = error[:, TT0 + 10 :].median(-1).values < 150
    assert back.sum() >= 12, error[:, TT0 + 10 :].median(-1).values


def _sensor_inside_the_orbit(seed: int = 1):
    """The online model with the sensor at the centre of the target's orbit: the true bearing
    sweeps through every angle and crosses the +-pi ray once a lap (about every 13 steps)."""
    params = tracking_params("online")
    states = simulate_tracking(params, TB, TT, generator=torch.Generator().manual_seed(seed))["state"]
    centre = states[..., :2].mean((0, 1))
    return dataclasses.replace(params, sensor=(float(centre[0]), float(centre[1])))


def test_tracking_bearing_crossing_pi_known_model_tracks() -> None:
    """The known tracker follows the target through the +-pi ray with no loss of weight there.

    Measured (filter seeds 0-5): the mean log-evidence increment on steps within 0.14 rad of
    the ray is 0.11-0.15 below that of the other steps; with the bearing residual left
    unwrapped (a mutation of ``TrackingMeasurement.residual``) it is 0.51-0.57 below, so the
    bound of 0.3 tells the two apart. Per-stream median position errors stay under 51 m.
    """
    params = _sensor_inside_the_orbit()
    stream = simulate_tracking(params, TB, TT, generator=torch.Generator().manual_seed(1))
    bearing = measurement_function(stream["state"], params)[..., 1]
    jumps = (bearing[:, 1:] - bearing[:, :-1]).abs() > math.pi
    assert jumps.sum() >= 3 * TB  # the data really cross the ray, about 4 times a stream
    pf = _known_tracker(params)
    outputs, particles = pf.filter(_window(stream["observation"]))
    _assert_finite(outputs, particles)
    assert not outputs["degenerate"].any()
    settled = torch.arange(TT) >= 5
    near = (bearing.abs() > 3.0) & settled
    away = (bearing.abs() <= 3.0) & settled
    assert near.sum() > TB
    log_evidence = outputs["log_evidence"]
    gap = log_evidence[near].mean() - log_evidence[away].mean()
    assert gap > -0.3, gap
    ess = outputs["ess"] / TN
    assert ess[near].mean() > 0.5 * ess[away].mean()
    error = _position_error(outputs, stream)
    assert (error[:, 10:].median(-1).values < 100).all(), error[:, 10:].median(-1).values


def test_tracking_measurement_is_invariant_to_bearing_wraps() -> None:
    """An observed bearing and the same angle +-2 pi (outside ``(-pi, pi]``) have the same
    likelihood, and so do the two ends of the ray, ``pi`` and ``-pi``."""
    params = tracking_params("online")
    measurement = TrackingMeasurement(params)
    torch.manual_seed(0)
    x = initial_state(params, 3)[:, None].repeat(1, 50, 1)
    x[..., :2] += 500 * torch.randn(3, 50, 2)
    y = torch.tensor([[-60.0, 3.1], [-55.0, -3.1], [-58.0, 0.3]])
    reference = measurement.log_prob(y, x)
    assert torch.isfinite(reference).all()
    for turns in (1.0, -1.0):
        shifted = y.clone()
        shifted[:, 1] += turns * 2 * math.pi
        assert torch.allclose(measurement.log_prob(shifted, x), reference, atol=1e-3)
    ends = torch.tensor([[-60.0, math.pi], [-60.0, -math.pi]])
    at_pi, at_minus_pi = measurement.log_prob(ends, x[:1].expand(2, -1, -1)).unbind(0)
    assert torch.allclose(at_pi, at_minus_pi, atol=1e-3)


def _inject_tracking_faults(observation: torch.Tensor, start: int) -> torch.Tensor:
    """RSS 30 dB off (up, then down) and bearings at and just inside the +-pi ends."""
    observation = observation.clone()
    observation[:, start, 0] += 30.0
    observation[:, start + 1, 0] -= 30.0
    observation[:, start + 5, 1] = math.pi
    observation[:, start + 6, 1] = -math.pi + 1e-6
    observation[:, start + 7, 1] = math.pi - 1e-6
    observation[:, start + 8, 0] += 30.0
    observation[:, start + 8, 1] = -math.pi
    return observation


def test_tracking_faults_known_model_with_the_sensor_inside_the_orbit_stay_finite() -> None:
    """Where the bearing also crosses the ray, the faults of ``_inject_tracking_faults`` leave
    everything finite. The tracker may lose the target: after a single +30 dB RSS outlier,
    measured over filter seeds 0-4, 4-6 of the 16 streams ended more than 500 m off here,
    against 0-2 with the paper's sensor position."""
    params = _sensor_inside_the_orbit()
    stream = simulate_tracking(params, TB, TT, generator=torch.Generator().manual_seed(1))
    pf = _known_tracker(params)
    outputs, particles = pf.filter(_window(_inject_tracking_faults(stream["observation"], TT0)))
    _assert_finite(outputs, particles)
    assert not outputs["degenerate"].any()


@pytest.fixture(scope="module")
def tracking_data():
    return make_data(TrackingExperimentConfig(), 0, 60, 20, 20)


@pytest.mark.parametrize("measurement", ["flow", "known"])
def test_tracking_faults_nf_dpf_stay_finite_and_learning_continues(tracking_data, measurement: str) -> None:
    cfg = FilterConfig(
        hidden=[32], num_blocks=2, resampler="systematic", ess_threshold=1.0, measurement=measurement
    )
    torch.manual_seed(0)
    pf = make_filter(tracking_data, cfg, 100)
    optimizer = make_optimizer(pf.parameters(), lr=0.005)
    pretrain(pf, tracking_data.pretrain, optimizer, epochs=1, batch_size=10)  # two steps: off the identity
    stream = tracking_data.stream.clone()
    stream["observation"] = _inject_tracking_faults(stream["observation"], 20)
    with torch.no_grad():
        outputs, particles = pf.filter(stream.select("observation"))
    _assert_finite(outputs, particles)
    assert not outputs["degenerate"].any()
    for method in ("pretrained", "ol_dpf"):
        learner = OnlineLearner(pf, method, None if method == "pretrained" else optimizer, window_length=10)
        result = learner.run(stream)  # the NonFiniteError guard would raise on any NaN
        assert torch.isfinite(result.errors).all()
        for metrics in result.metrics:
            assert all(math.isfinite(v) for v in metrics.values()), (method, metrics)
    assert all(torch.isfinite(p).all() for p in pf.parameters())


# --- (c) an observation no particle can explain --------------------------------------------------


class BoundedSupportMeasurement(nn.Module):
    """A known Gaussian measurement truncated to ``|y - C x|_inf <= bound`` (log-density ``-inf``
    outside; the truncation's normaliser is omitted, negligible at 20 sigma)."""

    def __init__(self, inner: nn.Module, bound: float) -> None:
        super().__init__()
        self.inner, self.bound = inner, bound
        self.obs_dim, self.state_dim = inner.obs_dim, inner.state_dim

    def log_prob(self, y: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        log_p = self.inner.log_prob(y, x)
        outside = (y.unsqueeze(-2) - self.inner.mean_map(x)).abs().amax(-1) > self.bound
        return log_p.masked_fill(outside, -math.inf)


IMPOSSIBLE_ROW, CB, CT0, CT = 1, 3, 6, 20


def _impossible_stream(params: LGSSMParams, seed: int = 0) -> torch.Tensor:
    observation = simulate_lgssm(params, CB, CT, generator=torch.Generator().manual_seed(seed))["observation"]
    observation = observation.clone()
    observation[IMPOSSIBLE_ROW, CT0, 0] += 100 * SIGMA  # outside every particle's 20-sigma support
    return observation


@pytest.mark.parametrize("ess_threshold", [1.0, 0.5, 0.0])
@pytest.mark.parametrize("scheme", ["systematic", "multinomial", "stratified", "residual"])
def test_impossible_observation_is_flagged_and_the_filter_continues(scheme: str, ess_threshold) -> None:
    params = _lgssm()
    dynamics, known, prior = known_linear_gaussian(params)
    measurement = BoundedSupportMeasurement(known, bound=20 * SIGMA)
    torch.manual_seed(0)
    pf = build_filter(
        dynamics=dynamics,
        measurement=measurement,
        prior=prior,
        num_particles=N,
        resampler=scheme,
        ess_threshold=ess_threshold,
    ).double()
    observation = _impossible_stream(params)
    first, particles = pf.filter(_window(observation[:, : CT0 + 1]))
    flagged = torch.zeros(CB, CT0 + 1, dtype=torch.bool)
    flagged[IMPOSSIBLE_ROW, CT0] = True
    assert torch.equal(first["degenerate"], flagged)
    assert torch.isneginf(first["log_evidence"][flagged]).all()
    assert torch.isfinite(first["log_evidence"][~flagged]).all()
    assert torch.isfinite(first["estimate"]).all() and torch.isfinite(first["ess"]).all()
    assert first["ess"][IMPOSSIBLE_ROW, CT0].item() == pytest.approx(N)
    # the weights after the impossible step are uniform (reset by Weigh, or resampled)
    assert torch.allclose(particles["log_weight"][IMPOSSIBLE_ROW], torch.full((N,), -math.log(N), dtype=F64))
    second, particles = pf.filter(_window(observation[:, CT0 + 1 :]), particles)
    _assert_finite(second, particles)
    assert not second["degenerate"].any()
    if ess_threshold > 0:
        # the filter carried on as if the observation were missing: compare with the Kalman
        # filter that skips it (over the steps after it; measured max z 0.4-1.1)
        skipped = observation.clone()
        skipped[IMPOSSIBLE_ROW, CT0] = math.nan
        estimate = torch.cat([first["estimate"], second["estimate"]], 1)
        z = _z_to_kalman(params, estimate, skipped)
        assert z[:, CT0:].amax() < 3, z[:, CT0:]


def _bounded_nf_dpf(seed: int = 0) -> ParticleFilter:
    params = _lgssm(torch.float32)
    _, known, _ = known_linear_gaussian(params)
    torch.manual_seed(seed)
    pf = nf_dpf(
        D,
        D,
        GaussianPrior(torch.zeros(D), torch.eye(D)),
        num_particles=64,
        hidden=(8,),
        measurement=BoundedSupportMeasurement(known, bound=20 * SIGMA),
    )
    with torch.no_grad():
        for p in pf.parameters():
            if p.requires_grad:
                p.add_(0.05 * torch.randn_like(p))
    return pf


def test_impossible_observation_nf_dpf_degenerate_then_continues() -> None:
    pf = _bounded_nf_dpf()
    observation = _impossible_stream(_lgssm(torch.float32))
    with torch.no_grad():
        first, particles = pf.filter(_window(observation[:, : CT0 + 1]))
        assert first["degenerate"][IMPOSSIBLE_ROW, CT0] and first["degenerate"].sum() == 1
        assert torch.isneginf(first["log_evidence"][IMPOSSIBLE_ROW, CT0])
        assert torch.isfinite(first["estimate"]).all()
        assert torch.allclose(particles["log_weight"], torch.full((CB, 64), -math.log(64)))
        second, particles = pf.filter(_window(observation[:, CT0 + 1 :]), particles)
    _assert_finite(second, particles)
    assert not second["degenerate"].any()


def test_impossible_observation_stops_online_learning_with_a_named_error() -> None:
    """The ELBO of a window with an impossible step is -inf: ``ol_dpf`` stops with a
    ``NonFiniteError`` naming that window; the frozen filter runs on and reports it."""
    observation = _impossible_stream(_lgssm(torch.float32))
    stream = TensorDict({"observation": observation}, [CB, CT])
    pf = _bounded_nf_dpf()
    learner = OnlineLearner(pf, "ol_dpf", make_optimizer(pf.parameters()), window_length=5)
    with pytest.raises(NonFiniteError, match=r"non-finite loss at window 1 \(ol_dpf\)"):
        learner.run(stream)
    result = OnlineLearner(_bounded_nf_dpf(), "pretrained", window_length=5).run(stream)
    evidence = [m["log_evidence"] for m in result.metrics]
    assert evidence[1] == -math.inf and all(math.isfinite(v) for i, v in enumerate(evidence) if i != 1)


# --- (d) the NonFiniteError guard ----------------------------------------------------------------


def _nf_lgssm(seed: int = 0) -> ParticleFilter:
    torch.manual_seed(seed)
    return nf_dpf(D, D, GaussianPrior(torch.zeros(D), torch.eye(D)), num_particles=16, hidden=(8,))


def _stream(steps: int = 40) -> TensorDict:
    return simulate_lgssm(
        lgssm_params(D, "pretrain", "paper"), 2, steps, generator=torch.Generator().manual_seed(3)
    )


def _snapshot(pf: ParticleFilter) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in pf.state_dict().items()}


@pytest.mark.parametrize(
    "method, quantity", [("ol_dpf", "loss"), ("oracle", "loss"), ("pretrained", "state estimate")]
)
def test_nan_parameter_raises_non_finite_error_naming_window_and_quantity(method: str, quantity: str) -> None:
    pf = _nf_lgssm()
    weight = pf.step.module["likelihood"].measurement.mean_map.layer.weight
    with torch.no_grad():
        weight[0, 0] = math.nan
    before = _snapshot(pf)
    optimizer = None if method == "pretrained" else make_optimizer(pf.parameters())
    learner = OnlineLearner(pf, method, optimizer, window_length=10)
    with pytest.raises(NonFiniteError, match=rf"non-finite {quantity} at window 0 \({method}\)") as info:
        learner.run(_stream())
    assert "the update was not applied" in str(info.value)
    after = _snapshot(pf)
    for key, value in before.items():  # nothing moved (NaN == NaN here)
        if value.is_floating_point():
            assert torch.equal(value.isnan(), after[key].isnan()), key
            value, after[key] = value.nan_to_num(0.0), after[key].nan_to_num(0.0)
        assert torch.equal(value, after[key]), key


def test_huge_finite_gradients_are_not_called_non_finite() -> None:
    """Gradients near 1e20 are finite, but their float32 squares overflow: the guard must not
    stop pre-training there (it did, on one CPU, at step 34 of the main job), and Adam takes the
    step. The reported norm is the float64 norm of the gradients the hook let through."""
    pf = _nf_lgssm()
    weight = pf.step.module["propose"].proposal.noise.parameters().__next__()
    seen: list[torch.Tensor] = []

    def inflate(grad: torch.Tensor) -> torch.Tensor:
        grad = grad * 1e20
        seen.append(grad.double())
        return grad

    handle = weight.register_hook(inflate)
    before = weight.detach().clone()
    losses = pretrain(pf, _stream(10), make_optimizer(pf.parameters()), batch_size=2, epochs=1)
    handle.remove()
    assert len(losses) == 1 and math.isfinite(losses[0])
    assert torch.isfinite(weight).all() and not torch.equal(weight, before)
    assert seen[0].abs().max() > 1e19 and torch.isfinite(seen[0]).all()

    learner = OnlineLearner(pf, "ol_dpf", make_optimizer(pf.parameters()), window_length=10)
    handle = weight.register_hook(inflate)
    result = learner.run(_stream(10))
    handle.remove()
    reported = result.metrics[0]["grad_norm"]
    assert math.isfinite(reported) and reported >= seen[-1].norm().item() * (1 - 1e-6)


def test_gradient_norm_is_summed_in_float64() -> None:
    """Exact: gradients 3e19 and 4e19 have norm 5e19 (float32 squares would overflow)."""
    a, b = torch.nn.Parameter(torch.zeros(1)), torch.nn.Parameter(torch.zeros(1))
    a.grad, b.grad = torch.tensor([3e19]), torch.tensor([4e19])
    assert optim.clip_gradients([a, b], None).item() == pytest.approx(5e19, rel=1e-7)
    norm = optim.clip_gradients([a, b], max_norm=1.0)  # clipped to unit norm, the pre-clip norm reported
    assert norm.item() == pytest.approx(5e19, rel=1e-7)
    assert a.grad.item() == pytest.approx(0.6, rel=1e-5) and b.grad.item() == pytest.approx(0.8, rel=1e-5)


def test_ensemble_gradients_are_clipped_member_by_member() -> None:
    """Exact: member 0's gradient (3, 4) has norm 5 and is clipped to (0.6, 0.8); member 1's
    (0.3, 0.4) is under the bound and kept; the reported norm is over both members."""
    a, b = torch.nn.Parameter(torch.zeros(2, 1)), torch.nn.Parameter(torch.zeros(2, 1))
    a.grad, b.grad = torch.tensor([[3.0], [0.3]]), torch.tensor([[4.0], [0.4]])
    norm = optim.clip_gradients([a, b], max_norm=1.0, ensemble_size=2)
    assert norm.item() == pytest.approx(math.sqrt(25.0 + 0.25), rel=1e-7)
    torch.testing.assert_close(a.grad, torch.tensor([[0.6], [0.3]]), rtol=1e-5, atol=0.0)
    torch.testing.assert_close(b.grad, torch.tensor([[0.8], [0.4]]), rtol=1e-5, atol=0.0)
    c = torch.nn.Parameter(torch.zeros(3))
    c.grad = torch.ones(3)
    with pytest.raises(ValueError, match=r"member axis first \(2 members\), got a gradient of shape \(3,\)"):
        optim.clip_gradients([a, c], max_norm=1.0, ensemble_size=2)


def test_nan_gradient_midway_is_named_and_the_run_resumes_from_its_checkpoint(tmp_path) -> None:
    """A NaN gradient at window 3: 'non-finite gradient norm at window 3', the parameters are
    those after window 2, the checkpoint holds 3 windows, and resuming from it (without the
    fault) gives exactly the uninterrupted run."""
    stream = _stream(50)  # 5 windows of 10
    reference_pf = _nf_lgssm()
    torch.manual_seed(7)
    reference = OnlineLearner(reference_pf, "ol_dpf", make_optimizer(reference_pf.parameters())).run(stream)

    pf = _nf_lgssm()
    weight = pf.step.module["propose"].proposal.noise.parameters().__next__()
    calls, seen = [0], {}

    def poison(grad: torch.Tensor) -> torch.Tensor:
        calls[0] += 1
        if calls[0] == 4:  # the backward pass of window 3
            seen.update(_snapshot(pf))
            return torch.full_like(grad, math.nan)
        return grad

    handle = weight.register_hook(poison)
    path = tmp_path / "run.pt"
    learner = OnlineLearner(
        pf,
        "ol_dpf",
        make_optimizer(pf.parameters()),
        records=Recording(checkpoint_path=path, checkpoint_every=1),
    )
    torch.manual_seed(7)
    with pytest.raises(NonFiniteError, match=r"non-finite gradient norm at window 3 \(ol_dpf\)"):
        learner.run(stream)
    handle.remove()
    after = _snapshot(pf)
    assert all(torch.equal(seen[k], after[k]) for k in seen)  # the failing step was not taken
    assert read_checkpoint(path)["windows_done"] == 3

    resumed_pf = _nf_lgssm(seed=123)  # different weights: all state must come from the checkpoint
    resumed_learner = OnlineLearner(
        resumed_pf, "ol_dpf", make_optimizer(resumed_pf.parameters()), records=Recording(checkpoint_path=path)
    )
    resumed = resumed_learner.run(stream, resume=True)
    assert torch.equal(resumed.errors, reference.errors)
    strip = [{k: v for k, v in m.items() if k != "wall_time"} for m in resumed.metrics]
    assert strip == [{k: v for k, v in m.items() if k != "wall_time"} for m in reference.metrics]
    for key, value in _snapshot(resumed_pf).items():
        assert torch.equal(value, _snapshot(reference_pf)[key]), key


# --- (e) faults around the loop: a crash while writing a checkpoint, wandb failing to start -----


def test_crash_while_writing_a_checkpoint_keeps_the_previous_one(tmp_path, monkeypatch) -> None:
    """The third checkpoint write dies half-way (a partial temporary file, then ``OSError``):
    the checkpoint of two windows is intact, and resuming from it gives the uninterrupted run."""
    stream = _stream(50)
    reference_pf = _nf_lgssm()
    torch.manual_seed(7)
    reference = OnlineLearner(reference_pf, "ol_dpf", make_optimizer(reference_pf.parameters())).run(stream)

    path = tmp_path / "run.pt"
    real_write, writes = checkpoints._write_file, [0]

    def dying_write(tmp: Path, parts: list[bytes]) -> None:
        writes[0] += 1
        if writes[0] == 3:
            tmp.write_bytes(b"\x80\x02partial")
            raise OSError("No space left on device (simulated)")
        real_write(tmp, parts)

    monkeypatch.setattr(checkpoints, "_write_file", dying_write)
    pf = _nf_lgssm()
    learner = OnlineLearner(
        pf,
        "ol_dpf",
        make_optimizer(pf.parameters()),
        records=Recording(checkpoint_path=path, checkpoint_every=1),
    )
    torch.manual_seed(7)
    with pytest.raises(OSError, match="simulated"):
        learner.run(stream)
    monkeypatch.setattr(checkpoints, "_write_file", real_write)
    assert path.with_suffix(".pt.tmp").read_bytes() == b"\x80\x02partial"
    assert read_checkpoint(path)["windows_done"] == 2

    resumed_pf = _nf_lgssm(seed=123)
    resumed = OnlineLearner(
        resumed_pf, "ol_dpf", make_optimizer(resumed_pf.parameters()), records=Recording(checkpoint_path=path)
    ).run(stream, resume=True)
    assert torch.equal(resumed.errors, reference.errors)
    assert read_checkpoint(path)["windows_done"] == 5  # the stale .tmp was overwritten


def test_wandb_that_cannot_start_falls_back_to_csv(tmp_path, monkeypatch, capsys) -> None:
    import torchrl.record.loggers.wandb as torchrl_wandb

    from oldpf_td.loggers import make_logger

    class Unstartable:
        def __init__(self, *args, **kwargs) -> None:
            raise RuntimeError("wandb.init timed out (simulated)")

    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setattr(torchrl_wandb, "WandbLogger", Unstartable)
    logger = make_logger("wandb", "run", tmp_path, config={"seed": 0})
    assert type(logger).__name__ == "CSVLogger"
    assert "wandb unavailable (RuntimeError: wandb.init timed out (simulated)); logging to CSV" in (
        capsys.readouterr().out
    )
    pf = _nf_lgssm()
    OnlineLearner(pf, "ol_dpf", make_optimizer(pf.parameters()), records=Recording(logger=logger)).run(
        _stream(20)
    )
    rows = (tmp_path / "run" / "scalars" / "ol_dpf" / "loss.csv").read_text().split()
    assert [row.split(",")[0] for row in rows] == ["0", "1"]  # one row a window
    assert all(math.isfinite(float(row.split(",")[1])) for row in rows)
