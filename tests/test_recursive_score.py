"""The carried-score resampling gradients: ``recursive`` (oldpf_td.modules.recursive_score) and,
where the same property holds, ``paris`` (oldpf_td.modules.paris; its own tests are in
``test_paris_score.py``).

- Exact: with the parameters held fixed, the window gradients of ``recursive`` summed over
  windows equal, to rounding, the ``marginal`` gradient of one window over the whole history
  with the same draws (the carried ``d log W / d theta`` makes the windows' sum the full-history
  estimator), and those of ``paris`` the ``paris`` gradient of one window over the whole history,
  with every-step and adaptive resampling, missing observations, a defensive mixture proposal,
  and an ensemble.
- Against the exact score: the summed gradients approach autograd through the Kalman
  log-likelihood of ``y_{1:t}`` at t = 20, 40, 60; the truncated ``marginal`` does not.
- The Jacobian against a loop of reverse passes; ensemble rows equal single-member runs; a
  resumed run is bit-identical (both gradients); what it cannot differentiate is refused by name
  (both).
"""

from __future__ import annotations

import itertools

import pytest
import torch
from carried_scores import F64, errors, flat, kalman_scores, learned, lgssm_filter, params_of, windowed
from tensordict import TensorDict

from oldpf_td.data.lgssm import simulate_lgssm
from oldpf_td.experiments.config_schema import FilterConfig
from oldpf_td.experiments.filters_from_config import elbo_options, resampling_gradient
from oldpf_td.modules.filter import ParticleFilter, build_filter
from oldpf_td.modules.gradients import resampling_gradient_mode
from oldpf_td.modules.linear_gaussian import LGSSMParams
from oldpf_td.modules.paris import SCORE_CLOUD_PARIS_STATISTIC, SCORE_PARIS_STATISTIC
from oldpf_td.modules.priors import GaussianPrior
from oldpf_td.modules.recursive_score import (
    SCORE_CLOUD_LOG_WEIGHT,
    SCORE_LOG_WEIGHT,
    ParameterLayout,
    log_weight_jacobian,
)
from oldpf_td.modules.resampling import Resampler
from oldpf_td.objectives import OnlineELBOLoss
from oldpf_td.online import LearningOptions, OnlineLearner, Recording
from oldpf_td.optim import make_optimizer

CASES = {
    "every step": {},
    "adaptive, missing rows": {"ess_threshold": 0.5, "missing": True},
    "defensive mixture, adaptive": {"ess_threshold": 0.5, "defensive": True},
    "ensemble of 2, adaptive": {"ess_threshold": 0.5, "ensemble_size": 2},
}


#: Each carried gradient's score leaves, and the gradient of one window its windows add up to.
CARRIED = {
    "recursive": ((SCORE_LOG_WEIGHT, SCORE_CLOUD_LOG_WEIGHT), "marginal"),
    "paris": ((SCORE_PARIS_STATISTIC, SCORE_CLOUD_PARIS_STATISTIC), "paris"),
}


@pytest.mark.parametrize("gradient", list(CARRIED))
@pytest.mark.parametrize("case", list(CASES))
def test_the_windows_add_up_to_the_gradient_of_the_whole_history(lgssm, case, gradient) -> None:
    options = dict(CASES[case])
    missing = options.pop("missing", False)
    params = params_of(lgssm)
    pf = lgssm_filter(params, 40, **options)
    if options.get("ensemble_size"):
        with torch.no_grad():  # members that differ
            for p in learned(pf):
                p[1].add_(0.1)
    y = simulate_lgssm(params, 4, 30, generator=torch.Generator().manual_seed(1))["observation"]
    if missing:
        y[1, 9:12] = float("nan")  # across a window boundary
        y[2, 20] = float("nan")  # a window's first step
    members = options.get("ensemble_size")
    whole = OnlineELBOLoss(pf, members, resampling_gradient=CARRIED[gradient][1])
    out = whole(TensorDict({"observation": y}, [4, 30]), generator=torch.Generator().manual_seed(5))
    expected = flat(torch.autograd.grad(-out["loss_elbo"], learned(pf)))
    carried = OnlineELBOLoss(pf, members, resampling_gradient=gradient)
    summed = windowed(carried, y, 10, seed=5)[-1]
    truncated = windowed(OnlineELBOLoss(pf, members, resampling_gradient="marginal"), y, 10, seed=5)[-1]
    assert torch.isfinite(expected).all()
    # Float64 rounding over 30 steps: measured below 1e-14; the truncation differs by order 1.
    torch.testing.assert_close(summed, expected, rtol=1e-9, atol=1e-9)
    assert (truncated - expected).norm() > 0.05 * expected.norm()


def test_the_recursive_score_approaches_the_kalman_score_and_the_truncated_one_does_not(lgssm) -> None:
    """16 filters (N = 100, resampling every step) on one series of 60 steps, windows of 10.

    Measured over seeds 0-7 (the spread of the Monte Carlo error): ``recursive`` at t = 20 has
    cosine >= 0.967 and relative error 0.13 +- 0.06 (max 0.26), at t = 40 and 60 cosine >= 0.99
    and relative error 0.08-0.11 +- 0.03 (max 0.14); ``marginal`` at t = 20 has relative error
    0.53 +- 0.02 and at t = 40 0.30 +- 0.02 (truncation, not noise). The bounds sit about three
    standard deviations from the ``recursive`` means and five or more from ``marginal``'s.
    """
    params = params_of(lgssm)
    pf = lgssm_filter(params, 100)
    y = simulate_lgssm(params, 1, 60, generator=torch.Generator().manual_seed(1))["observation"]
    y = y.expand(16, -1, -1)
    exact = kalman_scores(pf, params, y[:1], (20, 40, 60))
    full = windowed(OnlineELBOLoss(pf, resampling_gradient="recursive"), y, 10, seed=0)
    truncated = windowed(OnlineELBOLoss(pf, resampling_gradient="marginal"), y, 10, seed=0)
    bounds = {20: (0.95, 0.32), 40: (0.97, 0.2), 60: (0.97, 0.2)}
    for (end, (min_cosine, max_error)), reference in zip(bounds.items(), exact, strict=True):
        cosine, error = errors(full[end // 10 - 1], reference)
        assert cosine >= min_cosine and error <= max_error, (end, cosine, error)
    assert errors(truncated[1], exact[0])[1] >= 0.43
    assert errors(truncated[3], exact[1])[1] >= 0.22


@pytest.mark.parametrize("method", ["forward", "reverse"])
def test_the_jacobian_is_that_of_a_loop_of_reverse_passes_member_by_member(lgssm, method) -> None:
    params = params_of(lgssm)
    pf = lgssm_filter(params, 6, 0.5, ensemble_size=2)
    y = simulate_lgssm(params, 2, 4, generator=torch.Generator().manual_seed(2))["observation"]
    with torch.no_grad():
        for p in learned(pf):
            p[1].mul_(0.9)
    with resampling_gradient_mode("marginal"):
        _, final = pf.filter(TensorDict({"observation": y}, [2, 4]))
    layout = ParameterLayout(learned(pf), 2)
    outputs = [final["log_weight"], final["cloud_log_weight"]]
    assert all(output.requires_grad for output in outputs)
    for output, jacobian in zip(outputs, log_weight_jacobian(outputs, layout, method), strict=True):
        for b, i in itertools.product(range(2), range(6)):
            rows = torch.autograd.grad(output[b, i], layout.parameters, retain_graph=True, allow_unused=True)
            rows = [torch.zeros_like(p) if g is None else g for p, g in zip(layout.parameters, rows)]
            torch.testing.assert_close(jacobian[b, i], flat(g[b] for g in rows), rtol=1e-10, atol=1e-12)
            assert not flat(g[1 - b] for g in rows).any(), "a row depends on its own member only"


@pytest.mark.parametrize("gradient", list(CARRIED))
def test_ensemble_rows_equal_the_single_member_runs(lgssm, gradient) -> None:
    """Member k's rows (draws shared by the batch through one generator) are those of a filter
    with member k's parameters alone: particles, weights and carried scores."""
    params = params_of(lgssm)
    ensemble = lgssm_filter(params, 20, 0.5, ensemble_size=2)
    with torch.no_grad():
        for p in learned(ensemble):
            p[1].mul_(0.8)
    y = simulate_lgssm(params, 2, 20, generator=torch.Generator().manual_seed(3))["observation"]
    finals = {}
    for name, pf, members in [("ensemble", ensemble, 2)] + [
        (f"member {k}", _single(params, ensemble, k), None) for k in range(2)
    ]:
        loss, particles = OnlineELBOLoss(pf, members, resampling_gradient=gradient), None
        generator = torch.Generator().manual_seed(7)
        for start in (0, 10):
            window = TensorDict({"observation": y[:, start : start + 10]}, [2, 10])
            particles = loss(window, particles, generator=generator)["particles"]
        finals[name] = particles
    for k in range(2):
        for key in ("x", "log_weight", *CARRIED[gradient][0]):
            torch.testing.assert_close(
                finals["ensemble"][key][k], finals[f"member {k}"][key][k], rtol=1e-9, atol=1e-11
            )


def _single(params: LGSSMParams, ensemble: ParticleFilter, member: int) -> ParticleFilter:
    pf = lgssm_filter(params, 20, 0.5)
    with torch.no_grad():
        for p, q in zip(learned(pf), learned(ensemble), strict=True):
            p.copy_(q[member])
    return pf


def _learner(params: LGSSMParams, path, gradient: str) -> OnlineLearner:
    pf = lgssm_filter(params, 16, 0.5)
    return OnlineLearner(
        pf,
        "ol_dpf",
        make_optimizer(pf.parameters(), "adam", lr=0.01),
        window_length=10,
        options=LearningOptions(elbo_options={"resampling_gradient": gradient}),
        records=Recording(checkpoint_path=path, checkpoint_every=1),
    )


@pytest.mark.parametrize("gradient", list(CARRIED))
def test_a_resumed_run_is_the_uninterrupted_run_to_the_bit(lgssm, tmp_path, gradient) -> None:
    params = params_of(lgssm)
    stream = simulate_lgssm(params, 2, 40, generator=torch.Generator().manual_seed(4))
    torch.manual_seed(1)
    reference_learner = _learner(params, None, gradient)
    reference = reference_learner.run(stream)
    path = tmp_path / "run.pt"
    torch.manual_seed(1)
    _learner(params, path, gradient).run(stream, stop_after=2)
    torch.manual_seed(12345)  # resumed: the RNG state is the checkpoint's
    learner = _learner(params, path, gradient)
    resumed = learner.run(stream, resume=True)
    assert torch.equal(reference.errors, resumed.errors) and torch.equal(reference.evidence, resumed.evidence)
    assert set(resumed.particles.keys()) >= set(CARRIED[gradient][0])
    for key in resumed.particles.keys():
        assert torch.equal(reference.particles[key], resumed.particles[key]), key
    for p, q in zip(reference_learner.particle_filter.parameters(), learner.particle_filter.parameters()):
        assert torch.equal(p, q)


@pytest.mark.parametrize("gradient", list(CARRIED))
def test_what_a_carried_score_cannot_differentiate_is_refused_by_name(lgssm, gradient) -> None:
    params = params_of(lgssm)
    pf = lgssm_filter(params, 8)
    dynamics, measurement = pf.step.module["propose"].dynamics, pf.step.module["likelihood"].measurement
    prior = GaussianPrior(params.initial_mean, params.initial_cov).double()

    def with_resampler(resampler: Resampler) -> ParticleFilter:
        return build_filter(
            dynamics=dynamics, measurement=measurement, prior=prior, num_particles=8, resampler=resampler
        )

    with pytest.raises(ValueError, match=f"resampling_gradient='{gradient}' needs ancestor indices"):
        OnlineELBOLoss(with_resampler(Resampler("ot")), resampling_gradient=gradient)
    with pytest.raises(ValueError, match=f"'{gradient}' does not support soft resampling"):
        OnlineELBOLoss(with_resampler(Resampler("systematic", soft_alpha=0.5)), resampling_gradient=gradient)

    class NoDensity(torch.nn.Module):
        state_dim = 2

        def sample(self, x_prev: torch.Tensor) -> torch.Tensor:
            return x_prev

    no_density = build_filter(dynamics=NoDensity(), measurement=measurement, prior=prior, num_particles=8)
    with pytest.raises(
        TypeError, match=f"dynamics NoDensity has no log_prob method, which resampling_gradient='{gradient}'"
    ):
        OnlineELBOLoss(no_density, resampling_gradient=gradient)
    shared = torch.nn.Parameter(torch.zeros(3))
    expected = r"parameter '{}' has shape \(3,\), expected a leading dimension 2"
    with pytest.raises(ValueError, match=expected.format(0)):
        ParameterLayout([shared], ensemble_size=2)
    ensemble = lgssm_filter(params, 8, ensemble_size=2)
    ensemble.register_parameter("shared", shared)
    with pytest.raises(ValueError, match=expected.format("shared")):
        OnlineELBOLoss(ensemble, 2, resampling_gradient=gradient)
    loss = OnlineELBOLoss(pf, resampling_gradient=gradient)
    window = TensorDict({"observation": torch.zeros(2, 3, 2, dtype=F64)}, [2, 3])
    particles = loss(window)["particles"]
    key = CARRIED[gradient][0][0]
    particles[key] = particles[key][..., :3]
    with pytest.raises(ValueError, match=rf"'{key}': expected shape \(2, 8, 8\)"):
        loss(window, particles)


def test_the_filter_config_selects_the_recursive_score() -> None:
    assert elbo_options(FilterConfig(resampling_gradient="recursive"))["resampling_gradient"] == "recursive"
    with pytest.raises(ValueError, match=r"filter\.resampling_gradient=recursive needs ancestor indices"):
        resampling_gradient(FilterConfig(resampler="ot", resampling_gradient="recursive"))
