"""Tests of the particle filter (oldpf_td.modules.filter) against the exact Kalman filter.

Statistical checks run ``B`` independent copies of one observation sequence as the
rows of one batch (every random draw is independent across rows), so the spread of
the copies gives the Monte Carlo error of the filter itself. Kalman comparisons are
in float64.
"""

from __future__ import annotations

import dataclasses
import gc
import math

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from oldpf_td.data.kalman import KalmanResult, kalman_filter
from oldpf_td.modules.dynamics import FlowDynamics
from oldpf_td.modules.filter import ParticleFilter, build_filter
from oldpf_td.modules.linear_gaussian import known_linear_gaussian
from oldpf_td.modules.maps import FixedAffine, ResidualMLP
from oldpf_td.modules.nfdpf import flow_dynamics, flow_proposal, nf_dpf
from oldpf_td.modules.noise import DiagonalGaussianNoise
from oldpf_td.modules.priors import GaussianPrior
from oldpf_td.modules.proposals import FlowProposal

pytestmark = pytest.mark.usefixtures("single_thread")

F64 = torch.float64
T = 15  # steps of the Kalman comparisons


@pytest.fixture(autouse=True)
def _seed() -> None:
    torch.manual_seed(0)


def _assert_means_match(estimate: torch.Tensor, kf: KalmanResult, z: float = 6.0) -> None:
    """The filtering means of ``B`` independent filter runs agree with the Kalman means.

    ``estimate`` is ``(B, T, dx)`` and ``kf`` holds the same sequence for all rows (its
    batch is 1) or one sequence per row. For every step and coordinate the error's mean
    over the ``B`` copies is a Student t statistic with ``B - 1`` degrees of freedom once
    divided by its standard error: with ``B = 32``, ``P(|t| > 6) ~ 1e-6``, so over a few
    hundred comparisons a false alarm is negligible. The filter's own bias is ``O(1/N)``,
    about 0.2 standard errors at ``N = 1000``, ``B = 32`` (measured: the largest |t| over
    all cases and several seeds is about 3.6). A filter that ignored or misweighted the
    observations would be off by a fraction of ``sqrt(diag P)``, tens of standard errors.
    """
    b = estimate.shape[0]
    error = (estimate.detach() - kf.means) / kf.covs.diagonal(dim1=-2, dim2=-1).sqrt()
    t = error.mean(0) / (error.std(0) / math.sqrt(b))
    assert float(t.abs().max()) < z, t
    # Efficiency sanity check: the error of one run is a small fraction of the posterior
    # spread (measured about 0.07-0.15 here); a bad filter has errors of order 1.
    assert float(error.square().mean().sqrt()) < 0.3


# --------------------------------------------------------------------------- against Kalman


KALMAN_CASES = [
    (2, 2, "systematic", 1.0),
    (2, 2, "multinomial", 0.5),
    (2, 2, "stratified", 1.0),
    (2, 2, "residual", 0.5),
    (5, 3, "systematic", 0.5),
    (5, 3, "multinomial", 1.0),
    (5, 3, "stratified", 0.5),
    (5, 3, "residual", 1.0),
]


@pytest.mark.parametrize(("dx", "dy", "scheme", "threshold"), KALMAN_CASES)
def test_bootstrap_filter_matches_kalman_means(
    dx: int, dy: int, scheme: str, threshold: float, lgssm, observations, window, true_filter
) -> None:
    params = lgssm(dx, dy)
    y = observations(params, T)
    kf = kalman_filter(params, y)
    n, b = 1000, 32
    pf = true_filter(params, n, scheme, threshold)
    with torch.no_grad():
        outputs, particles = pf.filter(window(y, b))
    assert outputs.batch_size == (b, T)
    assert outputs["estimate"].shape == (b, T, dx) and outputs["estimate"].dtype == F64
    _assert_means_match(outputs["estimate"], kf)

    ess, resampled = outputs["ess"], outputs["resampled"]
    assert bool(((ess >= 1 - 1e-9) & (ess <= n + 1e-9)).all())
    if threshold >= 1.0:
        assert bool(resampled.all())
    else:
        assert torch.equal(resampled, ess < threshold * n)
        assert bool(resampled.any()) and not bool(resampled.all())  # adaptive really adapts
    assert not bool(outputs["degenerate"].any())
    assert particles.batch_size == (b, n)
    torch.testing.assert_close(torch.logsumexp(particles["log_weight"], -1), torch.zeros(b, dtype=F64))


@pytest.mark.parametrize(
    ("dx", "dy", "scheme", "threshold"), [(2, 2, "systematic", 1.0), (5, 3, "stratified", 0.5)]
)
def test_likelihood_estimate_is_unbiased(
    dx: int, dy: int, scheme: str, threshold: float, lgssm, observations, window, true_filter
) -> None:
    params = lgssm(dx, dy)
    y = observations(params, T)
    exact = float(kalman_filter(params, y).log_likelihood)
    runs = 1000  # M independent estimates of log p(y_{1:T})
    pf = true_filter(params, 100, scheme, threshold)
    with torch.no_grad():
        outputs, _ = pf.filter(window(y, runs))
    log_z = outputs["log_evidence"].sum(-1)
    assert bool(torch.isfinite(log_z).all())
    # Z-hat = exp(log_z) is unbiased for Z. The log of the average of M estimates has, by
    # the delta method, standard error std(Z-hat) / mean(Z-hat) / sqrt(M) (computed on
    # exp(l - max) for stability); its own bias, -relvar / (2M), is negligible. With the
    # spread of log_z here (sd ~0.6) the tolerance is about 0.1 nats.
    log_mean = float(torch.logsumexp(log_z, 0)) - math.log(runs)
    ratio = (log_z - log_z.max()).exp()
    standard_error = float(ratio.std() / ratio.mean()) / math.sqrt(runs)
    assert abs(log_mean - exact) < 5 * standard_error, (log_mean, exact, standard_error)
    # Jensen: E[log Z-hat] < log Z. The gap (about var(log_z) / 2 = 0.2 nats here) is
    # ten standard errors of the mean of log_z, and a few nats at most.
    gap = exact - float(log_z.mean())
    assert 5 * float(log_z.std()) / math.sqrt(runs) < gap < 3.0


def _perturbed_flow_proposal(dx: int, dy: int, perturb, seed: int = 0) -> FlowProposal:
    """The learned NF-DPF proposal with random (non-identity) flow and mean network.

    The base scale 1.5 is wider than the true transition noise (sd 0.71), so that even
    after the perturbed flow rescales it the importance weights stay bounded.
    """
    gen = torch.Generator().manual_seed(seed)
    proposal = flow_proposal(dx, dy, hidden=(16,), scale=1.5).double()
    perturb(proposal.flow, 0.15, gen)
    perturb(proposal.base_mean, 0.05, gen)
    return proposal


@pytest.mark.parametrize(("dx", "dy", "missing"), [(2, 2, True), (3, 2, False)])
def test_flow_proposal_filter_is_consistent(
    dx: int, dy: int, missing: bool, lgssm, observations, window, true_filter, perturb
) -> None:
    # The proposal only changes efficiency: with the weights
    # log p(y|x) + log p(x|x_prev) - log q(x|x_prev, y) the filter still targets the exact
    # posterior. (Measured: dropping the flow's log-determinant from log q gives |t| > 19
    # here; the correct weights give |t| < 3.5.) On missing steps the filter must propose
    # from the dynamics (there is no y to weigh a proposal's particles).
    params = lgssm(dx, dy)
    steps = 12
    y = observations(params, steps)
    if missing:
        y[:, [3, 4, 8]] = math.nan
    kf = kalman_filter(params, y)
    proposal = _perturbed_flow_proposal(dx, dy, perturb)
    pf = true_filter(params, 2000, "systematic", 1.0, proposal=proposal)
    with torch.no_grad():
        outputs, _ = pf.filter(window(y, 32))
    _assert_means_match(outputs["estimate"], kf)
    assert float(outputs["ess"].mean()) < 0.5 * 2000  # the proposal is really not the posterior


# --------------------------------------------------------------------------- densities


def _log_det_jacobian(fn, points: torch.Tensor) -> torch.Tensor:
    """``log|det d fn / d x|`` at each point ``(K, d)``, by autograd.

    Independent of the log-determinants the flows compute for themselves.
    """
    out = []
    for point in points:
        jac = torch.autograd.functional.jacobian(fn, point)
        out.append(torch.linalg.slogdet(jac)[1])
    return torch.stack(out)


def test_flow_proposal_log_q_is_the_density_of_its_samples(perturb) -> None:
    dx, dy, b, n = 3, 2, 4, 50
    proposal = _perturbed_flow_proposal(dx, dy, perturb)
    perturb(proposal.flow, 0.3)  # strongly non-identity
    x_prev = torch.randn(b, n, dx, dtype=F64)
    y = torch.randn(b, dy, dtype=F64)
    with torch.no_grad():
        x, log_q = proposal.sample(x_prev, y)
        assert x.shape == (b, n, dx) and log_q.shape == (b, n)
        # The inverse path (change of variables through F^-1) gives the same density.
        torch.testing.assert_close(proposal.log_prob(x, x_prev, y), log_q, rtol=1e-10, atol=1e-10)

    # Independently: log q(x) = log h(F^-1(x)) + log|det dF^-1/dx|, with the Jacobian by autograd.
    k = 6
    xs, prevs, ctx = x[0, :k], x_prev[0, :k], y[0]

    def inverse(point: torch.Tensor) -> torch.Tensor:
        return proposal.flow.inverse(point[None], context=ctx[None])[0][0]

    base = torch.stack([inverse(p) for p in xs]).detach()
    mean = proposal.base_mean(torch.cat([prevs, ctx.expand(k, dy)], -1)).detach()
    scale = proposal.noise.scale(base).detach()
    log_h = torch.distributions.Normal(mean, scale).log_prob(base).sum(-1)
    expected = log_h + _log_det_jacobian(inverse, xs)
    torch.testing.assert_close(log_q[0, :k], expected, rtol=1e-8, atol=1e-8)


def test_flow_free_proposal_is_the_gaussian_base(perturb) -> None:
    dx, dy = 2, 3
    base_mean = ResidualMLP(dx + dy, dx, hidden=(8,), linear_weight=torch.randn(dx, dx + dy))
    noise = DiagonalGaussianNoise(dx, scale=torch.tensor([0.4, 1.7]))
    proposal = perturb(FlowProposal(dx, dy, base_mean, noise, flow=None).double(), 0.2)
    x_prev, y = torch.randn(3, 20, dx, dtype=F64), torch.randn(3, dy, dtype=F64)
    with torch.no_grad():
        x, log_q = proposal.sample(x_prev, y)
        mean = base_mean(torch.cat([x_prev, y[:, None].expand(3, 20, dy)], -1))
        reference = torch.distributions.Normal(mean, noise.scale(x)).log_prob(x).sum(-1)
        torch.testing.assert_close(log_q, reference, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(proposal.log_prob(x, x_prev, y), reference, rtol=1e-12, atol=1e-12)


def _trapezoid_1d(log_density, centre: float, spread: float) -> float:
    """Integrate a 1-D density over ``centre +- 14 spread`` (Gaussian-like tails beyond: < 1e-40)."""
    grid = torch.linspace(centre - 14 * spread, centre + 14 * spread, 8001, dtype=F64)
    return float(torch.trapezoid(log_density(grid).exp(), grid))


def _trapezoid_2d(log_density, centre: torch.Tensor, spread: torch.Tensor, points: int = 601) -> float:
    """Integrate a 2-D density over the box ``centre +- 10 spread`` on a ``points``-square grid."""
    axes = [
        torch.linspace(float(c - 10 * s), float(c + 10 * s), points, dtype=F64)
        for c, s in zip(centre, spread)
    ]
    gx, gy = torch.meshgrid(*axes, indexing="ij")
    grid = torch.stack([gx, gy], -1).reshape(1, -1, 2)
    values = log_density(grid).exp().reshape(points, points)
    return float(torch.trapezoid(torch.trapezoid(values, axes[1], dim=1), axes[0]))


# The trapezoid rule on a fine uniform grid converges very fast for smooth, rapidly
# decaying densities (the flows are analytic: tanh networks), so 1e-4 (1-D) and 1e-3
# (2-D) leave a wide margin; a wrong log-determinant of a perturbed flow changes the
# volume by tens of percent.


def test_flow_proposal_integrates_to_one_in_1d(perturb) -> None:
    proposal = perturb(flow_proposal(1, 1, hidden=(8,), scale=0.8).double(), 0.4)
    x_prev, y = torch.tensor([[[0.3]]], dtype=F64), torch.tensor([[1.2]], dtype=F64)
    with torch.no_grad():
        samples, _ = proposal.sample(x_prev.expand(1, 4000, 1), y)
        centre, spread = float(samples.mean()), float(samples.std())

        def log_q(grid: torch.Tensor) -> torch.Tensor:
            g = grid[None, :, None]
            return proposal.log_prob(g, x_prev.expand_as(g), y)[0]

        assert abs(_trapezoid_1d(log_q, centre, spread) - 1.0) < 1e-4


def test_flow_proposal_integrates_to_one_in_2d(perturb) -> None:
    proposal = _perturbed_flow_proposal(2, 2, perturb)
    perturb(proposal.flow, 0.3)
    x_prev, y = torch.tensor([[[0.3, -0.5]]], dtype=F64), torch.tensor([[1.2, 0.4]], dtype=F64)
    with torch.no_grad():
        samples, _ = proposal.sample(x_prev.expand(1, 4000, 2), y)
        centre, spread = samples[0].mean(0), samples[0].std(0)

        def log_q(grid: torch.Tensor) -> torch.Tensor:
            return proposal.log_prob(grid, x_prev.expand_as(grid), y)[0]

        assert abs(_trapezoid_2d(log_q, centre, spread) - 1.0) < 1e-3


def _perturbed_dynamics(dim: int, perturb, normaliser: bool = False) -> FlowDynamics:
    state_normaliser = FixedAffine(torch.full((dim,), 0.5), torch.full((dim,), 2.0)) if normaliser else None
    dynamics = flow_dynamics(dim, hidden=(16,), scale=0.7, state_normaliser=state_normaliser).double()
    return perturb(dynamics, 0.3)


def test_flow_dynamics_log_prob_matches_its_samples(perturb) -> None:
    dynamics = _perturbed_dynamics(3, perturb, normaliser=True)
    x_prev = torch.randn(4, 30, 3, dtype=F64)
    with torch.no_grad():
        x, log_p = dynamics.sample_with_log_prob(x_prev)
        torch.testing.assert_close(dynamics.log_prob(x, x_prev), log_p, rtol=1e-10, atol=1e-10)

    # Independently of the flow's log-determinant bookkeeping: Jacobian by autograd.
    k = 5
    xs, prevs = x[0, :k], x_prev[0, :k]

    def inverse(point: torch.Tensor) -> torch.Tensor:
        return dynamics.flow.inverse(point[None])[0][0]

    base = torch.stack([inverse(p) for p in xs]).detach()
    mean = dynamics.mean_map(prevs).detach()
    log_g = torch.distributions.Normal(mean, dynamics.noise.scale(base).detach()).log_prob(base).sum(-1)
    torch.testing.assert_close(log_p[0, :k], log_g + _log_det_jacobian(inverse, xs), rtol=1e-8, atol=1e-8)


def test_flow_dynamics_integrates_to_one_in_1d(perturb) -> None:
    dynamics = _perturbed_dynamics(1, perturb)
    x_prev = torch.tensor([[[0.7]]], dtype=F64)
    with torch.no_grad():
        samples = dynamics.sample(x_prev.expand(1, 4000, 1))
        centre, spread = float(samples.mean()), float(samples.std())

        def log_p(grid: torch.Tensor) -> torch.Tensor:
            g = grid[None, :, None]
            return dynamics.log_prob(g, x_prev.expand_as(g))[0]

        assert abs(_trapezoid_1d(log_p, centre, spread) - 1.0) < 1e-4


def test_flow_dynamics_integrates_to_one_in_2d(perturb) -> None:
    dynamics = _perturbed_dynamics(2, perturb, normaliser=True)
    x_prev = torch.tensor([[[0.7, -0.2]]], dtype=F64)
    with torch.no_grad():
        samples = dynamics.sample(x_prev.expand(1, 4000, 2))
        centre, spread = samples[0].mean(0), samples[0].std(0)

        def log_p(grid: torch.Tensor) -> torch.Tensor:
            return dynamics.log_prob(grid, x_prev.expand_as(grid))[0]

        assert abs(_trapezoid_2d(log_p, centre, spread) - 1.0) < 1e-3


# --------------------------------------------------------------------------- missing observations


def test_missing_observations_match_kalman(lgssm, observations, window, true_filter) -> None:
    params = lgssm(2, 2)
    steps, copies = 12, 32
    y = observations(params, steps).expand(2, -1, -1).clone()
    y[0, [0, 4, 5, 11]] = math.nan  # first, consecutive and last steps
    y[1, [2, 7]] = math.nan
    kf = kalman_filter(params, y)  # one sequence per pattern
    rows = torch.arange(2).repeat_interleave(copies)  # rows 0..31: pattern 0, 32..63: pattern 1
    pf = true_filter(params, 1000)
    with torch.no_grad():
        outputs, _ = pf.filter(window(y[rows]))
    missing = torch.isnan(y[rows]).all(-1)
    log_evidence = outputs["log_evidence"]
    assert torch.equal(log_evidence[missing], torch.zeros(int(missing.sum()), dtype=F64))
    assert bool((log_evidence[~missing] != 0).all())
    for pattern in range(2):
        fields = (getattr(kf, f)[pattern : pattern + 1] for f in KalmanResult.__dataclass_fields__)
        _assert_means_match(outputs["estimate"][rows == pattern], KalmanResult(*fields))
    assert not bool(torch.isnan(outputs["estimate"]).any())


def test_partly_missing_observation_raises(lgssm, observations, window, true_filter) -> None:
    params = lgssm(2, 2)
    y = observations(params, 6).expand(2, -1, -1).clone()
    y[1, 3, 0] = math.nan
    with pytest.raises(ValueError, match=r"partly NaN observation at \(b, t\) = \(1, 3\)"):
        true_filter(params, 10).filter(window(y))


def test_flow_proposal_filter_with_missing_rows_has_finite_gradients() -> None:
    prior = GaussianPrior(torch.zeros(2), torch.eye(2))
    pf = nf_dpf(2, 2, prior, num_particles=32, hidden=(8,))
    for p in pf.parameters():  # non-identity flows, so every parameter matters
        with torch.no_grad():
            p.add_(0.1 * torch.randn_like(p))
    y = torch.randn(3, 8, 2)
    y[:, 0] = math.nan  # a step missing in every row
    y[1, 4] = math.nan
    y[2, 7] = math.nan
    outputs, particles = pf.filter(TensorDict({"observation": y}, [3, 8]))
    for key in ("estimate", "ess", "log_evidence"):
        assert bool(torch.isfinite(outputs[key]).all()), key
    assert bool(torch.isfinite(particles["x"]).all())
    missing = torch.isnan(y).all(-1)
    assert bool((outputs["log_evidence"][missing] == 0).all())
    loss = -outputs["log_evidence"].sum() + outputs["estimate"].square().sum()
    loss.backward()
    grads = [p.grad for p in pf.parameters() if p.requires_grad]
    assert grads and all(g is not None and bool(torch.isfinite(g).all()) for g in grads)


# --------------------------------------------------------------------------- degenerate weights


class _GatedMeasurement(nn.Module):
    """``log p(y|x) = 0``, except ``-inf`` for every particle when ``y[0] > 50`` (no particle fits)."""

    obs_dim = 1

    def log_prob(self, y: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        impossible = (y[:, 0] > 50)[:, None].expand(x.shape[:2])
        return torch.where(impossible, -math.inf, 0.0).to(x.dtype)


def test_degenerate_step_is_flagged_and_recovered(lgssm) -> None:
    params = lgssm(2, 2)
    dynamics, _, prior = known_linear_gaussian(params)
    pf = build_filter(
        dynamics=dynamics, measurement=_GatedMeasurement(), prior=prior, num_particles=20
    ).double()
    y = torch.zeros(2, 5, 1, dtype=F64)
    y[1, 2] = 100.0
    outputs, particles = pf.filter(TensorDict({"observation": y}, [2, 5]))
    expected = torch.zeros(2, 5, dtype=torch.bool)
    expected[1, 2] = True
    assert torch.equal(outputs["degenerate"], expected)
    assert math.isinf(float(outputs["log_evidence"][1, 2])) and float(outputs["log_evidence"][1, 2]) < 0
    assert bool(torch.isfinite(outputs["log_evidence"][~expected]).all())
    assert bool(torch.isfinite(outputs["estimate"]).all())  # weights reset to uniform
    torch.testing.assert_close(outputs["ess"][1, 2], torch.tensor(20.0, dtype=F64))
    assert bool(torch.isfinite(particles["log_weight"]).all())


@pytest.mark.parametrize("mode", ["values", "stop_gradient"])
def test_weigh_without_a_degenerate_row_skips_the_guard_bit_identically(mode, monkeypatch) -> None:
    """On the CPU a step with no degenerate row skips the ``-inf`` guard: the same weights,
    log-evidence and gradients as the guarded expression (forced by refusing host reads)."""
    from oldpf_td.modules import components

    gen = torch.Generator().manual_seed(3)
    prev = torch.log_softmax(torch.randn(3, 7, generator=gen, dtype=F64), -1)
    log_likelihood = torch.randn(3, 7, generator=gen, dtype=F64).requires_grad_(True)
    log_transition = torch.randn(3, 7, generator=gen, dtype=F64).requires_grad_(True)
    densities = (log_transition, log_transition.detach()) if mode != "values" else (None, None)

    def weighed() -> tuple[torch.Tensor, ...]:
        log_weight, log_evidence, degenerate = components.weigh(prev, log_likelihood, *densities, None, mode)
        inputs = [log_likelihood] + ([log_transition] if mode != "values" else [])
        grads = torch.autograd.grad((log_weight.sin().sum() + log_evidence.sum()), inputs)
        return (log_weight.detach(), log_evidence.detach(), degenerate, *grads)

    skipped = weighed()
    monkeypatch.setattr(components, "host_reads_are_cheap", lambda tensor: False)
    guarded = weighed()
    assert all(torch.equal(a, b) for a, b in zip(skipped, guarded)) and not skipped[2].any()


# --------------------------------------------------------------------------- bad input


@pytest.fixture
def small_filter(lgssm, true_filter) -> ParticleFilter:
    return true_filter(lgssm(2, 2), 10)


def _obs(b: int, length: int, dy: int = 2, dtype: torch.dtype = F64) -> TensorDict:
    return TensorDict({"observation": torch.randn(b, length, dy, dtype=dtype)}, [b, length])


def test_wrong_observation_dimension(small_filter: ParticleFilter) -> None:
    with pytest.raises(ValueError, match=r"expected shape \(2, 5, 2\), got \(2, 5, 3\)"):
        small_filter.filter(_obs(2, 5, dy=3))


def test_particles_with_mismatched_batch(small_filter: ParticleFilter) -> None:
    particles = small_filter.init_particles(3)
    with pytest.raises(ValueError, match=r"expected batch size \[2, 10\], got \[3, 10\]"):
        small_filter.filter(_obs(2, 5), particles)
    wrong_dim = particles[:2].clone()
    wrong_dim.set("x", torch.zeros(2, 10, 3, dtype=F64))
    with pytest.raises(ValueError, match="expected last dimension 2"):
        small_filter.filter(_obs(2, 5), wrong_dim)


def test_wrong_dtype(small_filter: ParticleFilter) -> None:
    with pytest.raises(ValueError, match=r"expected dtype torch.float64.*got torch.float32"):
        small_filter.filter(_obs(2, 5, dtype=torch.float32))


@pytest.mark.parametrize("num_particles", [0, -3, 2.5, "10", None])
def test_bad_num_particles(num_particles, lgssm) -> None:
    dynamics, measurement, prior = known_linear_gaussian(lgssm(2, 2))
    with pytest.raises(ValueError, match="num_particles"):
        build_filter(dynamics=dynamics, measurement=measurement, prior=prior, num_particles=num_particles)


def test_bool_num_particles_is_rejected(lgssm) -> None:
    # ``True`` is an ``int`` subclass; the data helpers (lgssm_params, simulate_lgssm)
    # reject bools as counts, the filter accepts ``num_particles=True`` as 1.
    dynamics, measurement, prior = known_linear_gaussian(lgssm(2, 2))
    with pytest.raises(ValueError, match="num_particles"):
        build_filter(dynamics=dynamics, measurement=measurement, prior=prior, num_particles=True)


def test_infinite_observation_names_its_location(small_filter: ParticleFilter) -> None:
    window = _obs(2, 5)
    window["observation"][1, 3, 0] = -math.inf
    with pytest.raises(ValueError, match=r"infinite value at \(b, t, k\) = \(1, 3, 0\)"):
        small_filter.filter(window)


def test_unknown_resampler(lgssm) -> None:
    dynamics, measurement, prior = known_linear_gaussian(lgssm(2, 2))
    with pytest.raises(ValueError, match=r"unknown resampler 'bogus'.*systematic"):
        build_filter(
            dynamics=dynamics, measurement=measurement, prior=prior, num_particles=5, resampler="bogus"
        )


@pytest.mark.parametrize(
    "bad",
    [
        TensorDict({"observation": torch.randn(2, 2, dtype=F64)}, [2]),
        TensorDict({"observation": torch.randn(2, 3, 1, 2, dtype=F64)}, [2, 3, 1]),
        torch.randn(2, 5, 2, dtype=F64),
        {"observation": torch.randn(2, 5, 2, dtype=F64)},
    ],
    ids=["batch-1d", "batch-3d", "tensor", "dict"],
)
def test_window_must_be_a_2d_tensordict(small_filter: ParticleFilter, bad) -> None:
    with pytest.raises(ValueError, match=r"batch size \[B, L\]"):
        small_filter.filter(bad)


def test_missing_observation_key(small_filter: ParticleFilter) -> None:
    with pytest.raises(KeyError, match="observation"):
        small_filter.filter(TensorDict({"obs": torch.randn(2, 5, 2, dtype=F64)}, [2, 5]))


def test_empty_window(small_filter: ParticleFilter) -> None:
    with pytest.raises(ValueError, match="length"):
        small_filter.filter(_obs(2, 0))


# --------------------------------------------------------------------------- carried state


def _split_equals_whole(pf: ParticleFilter, window: TensorDict) -> None:
    torch.manual_seed(7)
    first, carried = pf.filter(window[:, :5])
    second, last = pf.filter(window[:, 5:], carried)
    torch.manual_seed(7)
    whole, whole_last = pf.filter(window)
    assert first.batch_size == (window.batch_size[0], 5)
    for key in whole.keys():
        assert torch.equal(torch.cat([first[key], second[key]], 1), whole[key]), key
    assert torch.equal(last["x"], whole_last["x"])
    assert torch.equal(last["log_weight"], whole_last["log_weight"])


def test_carried_particles_continue_the_filter(lgssm, observations, window, true_filter) -> None:
    params = lgssm(5, 3)
    y = observations(params, 10).expand(3, -1, -1).clone()
    with torch.no_grad():
        _split_equals_whole(true_filter(params, 50, "multinomial", 0.5), window(y))


def test_carried_particles_continue_the_nf_dpf() -> None:
    pf = nf_dpf(2, 2, GaussianPrior(torch.zeros(2), torch.eye(2)), num_particles=20, hidden=(8,))
    with torch.no_grad():
        for p in pf.parameters():
            p.add_(0.1 * torch.randn_like(p))
        _split_equals_whole(pf, TensorDict({"observation": torch.randn(2, 10, 2)}, [2, 10]))


# --------------------------------------------------------------------------- ensembles


def test_ensemble_members_are_independent() -> None:
    members = 2
    pf = nf_dpf(
        2,
        2,
        GaussianPrior(torch.zeros(2), torch.eye(2)),
        num_particles=16,
        hidden=(8,),
        ensemble_size=members,
    )
    params = [p for p in pf.parameters() if p.requires_grad]
    assert params and all(p.shape[0] == members for p in params)
    with torch.no_grad():
        for p in params:
            p.add_(0.2 * torch.randn_like(p))
    window = TensorDict({"observation": torch.randn(1, 6, 2).expand(2, 6, 2).clone()}, [2, 6])

    def run() -> TensorDict:
        torch.manual_seed(11)  # the random draws are shared by the batch: same seed, same draws
        with torch.no_grad():
            return pf.filter(window)[0]

    before = run()
    # Same data and draws for both streams, different members: different outputs.
    assert not torch.equal(before["estimate"][0], before["estimate"][1])
    with torch.no_grad():
        for p in params:
            p[1].add_(0.5 * torch.randn_like(p[1]))  # only member 1 changes
    after = run()
    for key in ("estimate", "ess", "log_evidence"):
        assert torch.equal(after[key][0], before[key][0]), key  # stream 0 uses member 0 only
    assert not torch.equal(after["estimate"][1], before["estimate"][1])


# --------------------------------------------------------------------------- long windows


def _live_tensors() -> int:
    gc.collect()
    return sum(1 for obj in gc.get_objects() if issubclass(type(obj), torch.Tensor))


def test_a_long_window_without_gradient_keeps_no_tensor_per_step() -> None:
    """Without a gradient the per-step outputs are copied into tensors made at the first step:
    the live tensors at step 60 are those at step 10 (with a gradient they grow, as the graph
    must be kept), and the outputs equal the stacked ones bit for bit."""
    pf = nf_dpf(2, 2, GaussianPrior(torch.zeros(2), torch.eye(2)), num_particles=20, hidden=(8,))
    window = TensorDict({"observation": torch.randn(2, 60, 2)}, [2, 60])
    counts: dict[int, int] = {}

    def count(module, inputs, output) -> None:
        counts[len(counts) + 1] = _live_tensors() if len(counts) + 1 in (10, 60) else 0

    handle = pf.step.register_forward_hook(count)
    torch.manual_seed(3)
    with torch.no_grad():
        flat, flat_last = pf.filter(window)
    no_grad = counts.copy()
    counts.clear()
    torch.manual_seed(3)
    stacked, stacked_last = pf.filter(window)
    handle.remove()
    assert no_grad[60] == no_grad[10]
    assert counts[60] >= counts[10] + 50 * len(flat.keys())  # the check sees per-step tensors
    assert set(flat.keys()) == set(stacked.keys())
    for key in stacked.keys():
        assert flat[key].shape == stacked[key].shape and flat[key].dtype == stacked[key].dtype, key
        assert torch.equal(flat[key], stacked[key].detach()), key
    assert torch.equal(flat_last["x"], stacked_last["x"].detach())


def test_the_filter_infers_its_dimensions_from_its_parts_and_names_a_missing_one() -> None:
    from oldpf_td.modules.linear_gaussian import identity_measurement, random_walk_dynamics
    from oldpf_td.modules.priors import GaussianPrior

    pf = build_filter(
        dynamics=random_walk_dynamics(3),
        measurement=identity_measurement(3),
        prior=GaussianPrior(torch.zeros(3), torch.eye(3)),
        num_particles=5,
    )
    assert (pf.state_dim, pf.obs_dim) == (3, 3)

    class Prior(torch.nn.Module):  # states no state_dim
        def sample(self, batch_size: int, num_particles: int) -> torch.Tensor:
            return torch.zeros(batch_size, num_particles, 3)

    with pytest.raises(ValueError, match="state_dim: not given, and the prior has no 'state_dim'"):
        ParticleFilter(pf.step, Prior(), 5)
    assert ParticleFilter(pf.step, Prior(), 5, state_dim=3).obs_dim == 3


# --------------------------------------------------------------------------- the generator


@pytest.fixture
def drawing_filter(lgssm, observations, window, true_filter, perturb) -> tuple[ParticleFilter, TensorDict]:
    """A filter whose every part draws: the prior, a flow proposal, ESS-adaptive multinomial resampling."""
    params = lgssm(2, 2)
    proposal = _perturbed_flow_proposal(2, 2, perturb)
    pf = true_filter(params, 64, resampler="multinomial", ess_threshold=0.7, proposal=proposal)
    return pf, window(observations(params, 12), copies=3)


def _assert_same_run(a: tuple[TensorDict, TensorDict], b: tuple[TensorDict, TensorDict]) -> None:
    for first, second in zip(a, b, strict=True):
        for key in first.keys(include_nested=True, leaves_only=True):
            torch.testing.assert_close(first.get(key), second.get(key), rtol=0, atol=0)


def test_a_generator_draws_what_the_default_generator_seeded_alike_draws(drawing_filter) -> None:
    pf, window = drawing_filter
    with torch.no_grad():
        given = pf.filter(window, generator=torch.Generator().manual_seed(7))
        torch.manual_seed(7)
        default = pf.filter(window)
    _assert_same_run(given, default)
    assert bool(given[0]["resampled"].any())  # the resampler drew too


def test_a_generator_leaves_the_default_generator_untouched(drawing_filter) -> None:
    pf, window = drawing_filter
    before = torch.get_rng_state()
    with torch.no_grad():
        pf.filter(window, generator=torch.Generator().manual_seed(7))
    assert torch.equal(torch.get_rng_state(), before)


def test_consecutive_windows_on_one_generator_draw_as_one_window(drawing_filter) -> None:
    pf, window = drawing_filter
    with torch.no_grad():
        joined = pf.filter(window, generator=torch.Generator().manual_seed(3))
        generator = torch.Generator().manual_seed(3)
        first, carried = pf.filter(window[:, :5], generator=generator)
        second, carried = pf.filter(window[:, 5:], carried, generator=generator)
    split = (torch.cat([first, second], dim=1), carried)
    _assert_same_run(joined, split)


def test_the_generator_is_advanced_so_a_second_call_draws_afresh(drawing_filter) -> None:
    pf, window = drawing_filter
    generator = torch.Generator().manual_seed(3)
    with torch.no_grad():
        first, _ = pf.filter(window, generator=generator)
        second, _ = pf.filter(window, generator=generator)
    assert not torch.equal(first["estimate"], second["estimate"])


# --------------------------------------------------------------------------- outputs on request


def test_outputs_on_request_record_those_alone_and_draw_the_same(lgssm, observations, window) -> None:
    params = lgssm(2, 2)
    dynamics, measurement, prior = known_linear_gaussian(params)
    parts = {"dynamics": dynamics, "measurement": measurement, "prior": prior, "num_particles": 64}
    full = build_filter(**parts, resampler="multinomial").double()
    lean = build_filter(**parts, resampler="multinomial", outputs=["log_evidence", "ess"]).double()
    assert "estimate" not in lean.step.module.keys()  # not computed either
    data = window(observations(params, 12), copies=3)
    with torch.no_grad():
        torch.manual_seed(5)
        everything, carried = full.filter(data)
        torch.manual_seed(5)
        some, lean_carried = lean.filter(data)
    assert sorted(some.keys()) == ["ess", "log_evidence"]
    for key in some.keys():
        torch.testing.assert_close(some[key], everything[key], rtol=0, atol=0)
    torch.testing.assert_close(lean_carried["x"], carried["x"], rtol=0, atol=0)


def test_an_unknown_output_is_refused_by_name(lgssm) -> None:
    dynamics, measurement, prior = known_linear_gaussian(lgssm(2, 2))
    with pytest.raises(ValueError, match=r"outputs: unknown \['estimates'\]"):
        build_filter(
            dynamics=dynamics, measurement=measurement, prior=prior, num_particles=4, outputs=["estimates"]
        )


# --------------------------------------------------------------------------- label conditioning


def test_an_exact_label_restarts_the_filter_at_the_true_state_as_the_kalman_filter_does(
    lgssm, observations, window, true_filter
) -> None:
    """After an exact label at step ``s`` the exact posterior is the Kalman filter started from
    the label with zero covariance: the filter's means after ``s`` must match it (the same
    t statistic as the Kalman comparisons above), and its outputs up to ``s`` are the
    unlabelled filter's own (the same draws, to the bit)."""
    params = lgssm(2, 2)
    y = observations(params, T)
    s = 6
    truth = torch.tensor([3.0, -2.0], dtype=F64)  # far from the unlabelled filter's mean
    restarted = dataclasses.replace(params, initial_mean=truth, initial_cov=torch.zeros(2, 2, dtype=F64))
    kf = kalman_filter(restarted, y[:, s + 1 :])
    n, b = 1000, 32
    labels = torch.full((b, T, 2), math.nan, dtype=F64)
    labels[:, s] = truth
    pf = true_filter(params, n)
    with torch.no_grad():
        plain, _ = pf.filter(window(y, b), generator=torch.Generator().manual_seed(3))
        outputs, _ = pf.filter(window(y, b), labels=labels, generator=torch.Generator().manual_seed(3))
    torch.testing.assert_close(outputs["estimate"][:, : s + 1], plain["estimate"][:, : s + 1], rtol=0, atol=0)
    _assert_means_match(outputs["estimate"][:, s + 1 :], kf)
    assert not torch.allclose(plain["estimate"][:, s + 1], outputs["estimate"][:, s + 1], atol=0.1)


def test_a_label_on_the_last_step_is_the_carried_cloud_and_bad_labels_are_refused(
    lgssm, observations, window, true_filter
) -> None:
    params = lgssm(2, 2)
    y = observations(params, 4)
    pf = true_filter(params, 50)
    labels = torch.full((2, 4, 2), math.nan, dtype=F64)
    labels[1, 3] = torch.tensor([1.5, -0.5], dtype=F64)  # stream 1 only, on its last step
    _, particles = pf.filter(window(y, 2), labels=labels)
    assert torch.equal(particles["x"][1], labels[1, 3].expand(50, 2))
    torch.testing.assert_close(particles["log_weight"][1], torch.full((50,), -math.log(50), dtype=F64))
    assert not torch.equal(particles["x"][0], labels[1, 3].expand(50, 2))  # stream 0 unlabelled
    partly = labels.clone()
    partly[0, 2, 0] = 1.0
    with pytest.raises(ValueError, match=r"'labels': row \(b, t\) = \(0, 2\) is partly NaN"):
        pf.filter(window(y, 2), labels=partly)
    with pytest.raises(ValueError, match=r"labels: expected shape \(2, 4, 2\), got \(2, 3, 2\)"):
        pf.filter(window(y, 2), labels=labels[:, :3])
    with pytest.raises(ValueError, match=r"labels: expected dtype torch\.float64"):
        pf.filter(window(y, 2), labels=labels.float())
