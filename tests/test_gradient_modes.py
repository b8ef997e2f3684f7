"""The resampling-gradient estimators (oldpf_td.modules.gradients) against exact references."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from oldpf_td.gradient_check import (
    PARAMETER_GROUPS,
    cosine,
    estimated_gradients,
    exact_flow_log_likelihood,
    exact_gradient,
    flow_bias_gradients,
    flow_finite_difference,
    gradient_filter,
    simulate_observations,
)
from oldpf_td.modules import gradients
from oldpf_td.modules.gradients import CLOUD_LOG_WEIGHT, CLOUD_X, resampling_gradient_mode
from oldpf_td.modules.nfdpf import nf_dpf
from oldpf_td.modules.priors import GaussianPrior
from oldpf_td.modules.resampling import ancestor_schemes
from oldpf_td.objectives import OnlineELBOLoss

pytestmark = pytest.mark.usefixtures("single_thread")
MODES = ("values", "stop_gradient", "marginal")
F64 = torch.float64


def _window(steps: int, seed: int = 0, missing: bool = False) -> TensorDict:
    y = simulate_observations(steps, seed).expand(3, -1, -1).clone()
    if missing:
        y[1, 2] = float("nan")
    return TensorDict({"observation": y}, [3, steps])


def _parameters(pf) -> list[torch.Tensor]:
    return [p for p in pf.parameters() if p.requires_grad]


@pytest.mark.parametrize("kind", ["bootstrap", "flow proposal, adaptive, missing row"])
def test_forward_values_do_not_depend_on_the_estimator(kind):
    """Same seed, same draws, same values in every mode, across two carried windows."""
    values = {}
    for mode in MODES:
        torch.manual_seed(0)
        if kind == "bootstrap":
            pf = gradient_filter(40)
        else:
            prior = GaussianPrior(torch.zeros(3, dtype=F64), torch.eye(3, dtype=F64))
            pf = nf_dpf(
                3, 2, prior, num_particles=20, hidden=(8,), resampler="multinomial", ess_threshold=0.5
            )
            pf = pf.double()
        loss = OnlineELBOLoss(pf, resampling_gradient=mode)
        window = _window(8, missing=kind != "bootstrap")
        first = loss(window[:, :4])
        second = loss(window[:, 4:], first["particles"])
        values[mode] = torch.cat([first["log_evidence"], second["log_evidence"]], 1)
        torch.autograd.grad(first["loss_elbo"] + second["loss_elbo"], _parameters(pf), allow_unused=True)
    for mode in MODES[1:]:
        torch.testing.assert_close(values[mode], values["values"], rtol=1e-10, atol=1e-10)


def _fisher(pf, y, x_prev, x, log_weight):
    """``sum_i W_i grad [log p(x_i | x_prev_i) + log g(y | x_i)]`` from the models directly."""
    dynamics = pf.step.module["propose"].dynamics
    measurement = pf.step.module["likelihood"].measurement
    weight = log_weight.detach().exp()
    terms = dynamics.log_prob(x.detach(), x_prev.detach()) + measurement.log_prob(y, x.detach())
    return torch.autograd.grad((weight * terms).sum(), _parameters(pf))


def test_stop_gradient_of_one_step_is_the_fisher_identity():
    torch.manual_seed(1)
    pf = gradient_filter(50)
    pf.step.module["resample"].ess_threshold = 0.0  # keep the weighted candidates
    y = simulate_observations(1, seed=2)
    start = pf.init_particles(1)
    with resampling_gradient_mode("stop_gradient"):
        outputs, final = pf.filter(TensorDict({"observation": y}, [1, 1]), start)
    got = torch.autograd.grad(outputs["log_evidence"].sum(), _parameters(pf))
    expected = _fisher(pf, y[:, 0], start["x"], final["x"], final["log_weight"])
    for g, e in zip(got, expected, strict=True):
        torch.testing.assert_close(g, e, rtol=1e-9, atol=1e-9)


def test_marginal_second_step_uses_the_mixture_over_the_weighted_cloud():
    # Two steps: the second weight is g(y2 | x2_i) sum_j W1_j p(x2_i | x1_j) / stop_grad(same
    # mixture), with the first step's normalised weights W1 carrying their own gradient.
    # Rebuilt from the models' densities.
    torch.manual_seed(3)
    pf = gradient_filter(30)
    dynamics = pf.step.module["propose"].dynamics
    measurement = pf.step.module["likelihood"].measurement
    y = simulate_observations(2, seed=4)
    start = pf.init_particles(1)
    with resampling_gradient_mode("marginal"):
        first, middle = pf.filter(TensorDict({"observation": y[:, :1]}, [1, 1]), start)
        pf.step.module["resample"].ess_threshold = 0.0
        second, final = pf.filter(TensorDict({"observation": y[:, 1:]}, [1, 1]), middle)
    got = torch.autograd.grad((first["log_evidence"] + second["log_evidence"]).sum(), _parameters(pf))
    x0, x1, x2 = start["x"], middle[CLOUD_X], final["x"]
    # The first step (from the prior, no cloud yet) weighs each particle by its own ancestor:
    # g in value, with the gradient of log p(x1 | x0) as well.
    transition_1 = dynamics.log_prob(x1, x0)
    increment_1 = measurement.log_prob(y[:, 0], x1) + transition_1 - transition_1.detach()
    log_w1 = torch.log_softmax(increment_1, -1)
    torch.testing.assert_close(log_w1, middle[CLOUD_LOG_WEIGHT])  # the cloud the filter kept
    n = x1.shape[1]
    pairs = dynamics.log_prob(
        x2.unsqueeze(2).expand(1, n, n, 3).reshape(1, n * n, 3),
        x1.unsqueeze(1).expand(1, n, n, 3).reshape(1, n * n, 3),
    ).reshape(1, n, n)
    mixture = torch.logsumexp(pairs + log_w1.unsqueeze(1), -1)
    increment_2 = measurement.log_prob(y[:, 1], x2) + mixture - mixture.detach()
    log_z = torch.logsumexp(increment_1, -1) + torch.logsumexp(increment_2 - torch.log(torch.tensor(n)), -1)
    expected = torch.autograd.grad(log_z.sum(), _parameters(pf))
    for g, e in zip(got, expected, strict=True):
        torch.testing.assert_close(g, e, rtol=1e-8, atol=1e-8)


@pytest.fixture(scope="module")
def gradients_20_steps():
    """Each estimator's gradients on one 20-step sequence (8 filters each), and the exact one."""
    y = simulate_observations(20, seed=0)
    runs = {}
    for estimator, particles in [
        ("values", 2000),
        ("stop_gradient", 250),
        ("stop_gradient", 2000),
        ("marginal", 250),
    ]:
        torch.manual_seed(1)
        runs[estimator, particles] = estimated_gradients(y, estimator, particles, members=8)
    return exact_gradient(y), runs


def _relative_error(estimate: torch.Tensor, exact: torch.Tensor) -> float:
    return ((estimate - exact).norm(dim=-1).mean() / exact.norm()).item()


def test_consistent_estimators_approach_the_kalman_gradient_and_values_does_not(gradients_20_steps):
    # Measured (seed 0, 8 filters): stop_gradient's mean relative error 0.79 at N = 250 and
    # 0.26 at N = 2000 (sqrt(8) = 2.8 expected for a consistent estimator); marginal 0.35 at
    # N = 250; values keeps a norm 1.65 times the exact one for A at N = 2000 (its bias).
    exact, runs = gradients_20_steps
    coarse, fine = runs["stop_gradient", 250], runs["stop_gradient", 2000]
    assert _relative_error(fine, exact) < 0.5 * _relative_error(coarse, exact)
    a = PARAMETER_GROUPS["A"]
    for estimate in (fine, runs["marginal", 250]):
        assert abs(estimate[:, a].norm(dim=-1).mean() / exact[a].norm() - 1) < 0.15
        assert cosine(estimate[:, a], exact[a]).mean() > 0.9
    values = runs["values", 2000]
    assert values[:, a].norm(dim=-1).mean() / exact[a].norm() > 1.3  # biased, at 8 times the particles
    assert _relative_error(runs["marginal", 250], exact) < _relative_error(coarse, exact)


def test_the_estimators_are_accepted_by_the_loss_and_refused_when_unknown():
    pf = gradient_filter(10)
    for mode in ("stop_gradient", "marginal"):
        assert OnlineELBOLoss(pf, resampling_gradient=mode).resampling_gradient == mode
    with pytest.raises(ValueError, match="unknown resampling_gradient"):
        OnlineELBOLoss(pf, resampling_gradient="pathwise")
    with (
        pytest.raises(ValueError, match="unknown resampling gradient mode"),
        resampling_gradient_mode("other"),
    ):
        pass


def test_the_recomputed_mixture_gives_the_graph_kept_mixtures_gradient(monkeypatch):
    """``marginal`` recomputes its N x N pairs in the backward pass (to fit long windows in
    memory): the gradient is the one of the plain graph to float64 round-off."""
    y = simulate_observations(6, seed=2)
    torch.manual_seed(3)
    recomputed = estimated_gradients(y, "marginal", 60, members=2)
    monkeypatch.setattr(gradients, "checkpoint", lambda fn, *args, use_reentrant: fn(*args))
    torch.manual_seed(3)
    kept = estimated_gradients(y, "marginal", 60, members=2)
    torch.testing.assert_close(recomputed, kept, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("gradient_check", ["linear Gaussian", "flow dynamics"])
def test_the_pairwise_mixture_equals_the_mixture_over_expanded_pairs(monkeypatch, gradient_check):
    """``FlowDynamics.pairwise_log_prob`` (one matrix product for all pairs) against the generic
    path, ``log_prob`` on the N x M expanded pairs: the same marginal gradient, to round-off."""
    from oldpf_td.modules.dynamics import FlowDynamics

    y = simulate_observations(6, seed=4)

    def gradient() -> torch.Tensor:
        torch.manual_seed(5)
        if gradient_check == "linear Gaussian":
            return estimated_gradients(y, "marginal", 40, members=2)
        return flow_bias_gradients(y, "marginal", 40, members=2)

    pairwise = gradient()
    monkeypatch.delattr(FlowDynamics, "pairwise_log_prob")
    torch.testing.assert_close(pairwise, gradient(), rtol=1e-9, atol=1e-9)


def test_the_flow_models_exact_likelihood_matches_a_large_particle_filter():
    """The affine-flow reference (:func:`exact_flow_log_likelihood`) against the bootstrap
    filter's evidence at N = 20,000 (4 filters; their spread, about 0.15 nats, sets the bound)."""
    from oldpf_td.gradient_check import FLOW_BIAS, flow_filter

    y = simulate_observations(10, seed=0)
    exact = exact_flow_log_likelihood(y, tuple(torch.tensor(b, dtype=F64) for b in FLOW_BIAS))
    pf = flow_filter(20000)
    torch.manual_seed(0)
    with torch.no_grad():
        out, _ = pf.filter(TensorDict({"observation": y.to(F64).expand(4, -1, -1)}, [4, 10]))
    estimates = out["log_evidence"].sum(-1)
    assert abs(estimates.mean().item() - exact) < 0.3
    # A wrong offset or scale would move the likelihood by nats, not tenths.
    moved = tuple(torch.tensor(b, dtype=F64) + 0.2 for b in FLOW_BIAS)
    assert abs(exact_flow_log_likelihood(y, moved) - exact) > 1.0


@pytest.fixture(scope="module")
def flow_gradients():
    """The flow biases' gradients (10 steps) and the finite difference of the exact likelihood."""
    y = simulate_observations(10, seed=0)
    runs = {}
    for estimator, particles, members in [
        ("values", 1000, 16),
        ("stop_gradient", 1000, 64),
        ("marginal", 160, 8),
    ]:
        torch.manual_seed(1)
        runs[estimator] = flow_bias_gradients(y, estimator, particles, members)
    return flow_finite_difference(y), runs


def _mean_error_in_standard_errors(estimates: torch.Tensor, exact: torch.Tensor) -> float:
    """``|mean - exact|`` over the estimates' own standard error of the mean (both as norms)."""
    error = (estimates.mean(0) - exact).norm()
    standard_error = estimates.std(0).norm() / estimates.shape[0] ** 0.5
    return (error / (standard_error + 0.02 * exact.norm())).item()


def test_the_estimators_through_a_flow_dynamics_layer_against_a_finite_difference(flow_gradients):
    """Through a RealNVP dynamics layer: the mean of ``stop_gradient`` and of ``marginal`` lies
    within 4 of its own standard errors (plus 2% of the norm for the finite difference and the
    O(1/N) bias) of the exact likelihood's finite difference; ``values`` does not.

    Measured (seed 1): the mean's error is 1.1 standard errors for stop_gradient (N = 1,000,
    64 filters; cosine 0.995), 1.8 for marginal (N = 160, 8 filters; cosine 0.95) and 13 for
    values, whose mean has 4.6 times the exact norm.
    """
    exact, runs = flow_gradients
    for estimator in ("stop_gradient", "marginal"):
        assert _mean_error_in_standard_errors(runs[estimator], exact) < 4.0, estimator
        assert cosine(runs[estimator].mean(0, keepdim=True), exact).item() > 0.9, estimator
    assert _mean_error_in_standard_errors(runs["values"], exact) > 10.0


@pytest.mark.parametrize("resampler", ancestor_schemes())
def test_both_estimators_are_consistent_with_every_registered_resampler(resampler):
    """Over 10 steps, each estimator's mean (16 stop_gradient filters at N = 400, 8 marginal
    filters at N = 150) lies within 4 of its own standard errors of the exact Kalman gradient
    (measured: 1.0-1.8 standard errors for every scheme)."""
    y = simulate_observations(10, seed=0)
    exact = exact_gradient(y)
    for estimator, particles, members in [("stop_gradient", 400, 16), ("marginal", 150, 8)]:
        torch.manual_seed(1)
        estimates = estimated_gradients(y, estimator, particles, members, resampler=resampler)
        assert _mean_error_in_standard_errors(estimates, exact) < 4.0, (resampler, estimator)
