"""The ``recursive`` resampling gradient (oldpf_td.modules.recursive_score).

- Exact: with the parameters held fixed, the window gradients of ``recursive`` summed over
  windows equal, to rounding, the ``marginal`` gradient of one window over the whole history
  with the same draws (the carried ``d log W / d theta`` makes the windows' sum the full-history
  estimator), with every-step and adaptive resampling, missing observations, a defensive
  mixture proposal, and an ensemble.
- Against the exact score: the summed gradients approach autograd through the Kalman
  log-likelihood of ``y_{1:t}`` at t = 20, 40, 60; the truncated ``marginal`` does not.
- The Jacobian against a loop of reverse passes; ensemble rows equal single-member runs; a
  resumed run is bit-identical; what it cannot differentiate is refused by name.
"""

from __future__ import annotations

import itertools

import pytest
import torch
from tensordict import TensorDict

from oldpf_td.config_schema import FilterConfig
from oldpf_td.data.kalman import kalman_filter
from oldpf_td.data.lgssm import LGSSMParams, simulate_lgssm
from oldpf_td.filters import elbo_options, resampling_gradient
from oldpf_td.modules.defensive import IndependentGaussian, MixtureProposal, TransitionProposal
from oldpf_td.modules.filter import ParticleFilter, build_filter
from oldpf_td.modules.gradients import resampling_gradient_mode
from oldpf_td.modules.linear_gaussian import linear_gaussian_models
from oldpf_td.modules.priors import GaussianPrior
from oldpf_td.modules.recursive_score import (
    SCORE_CLOUD_LOG_WEIGHT,
    SCORE_LOG_WEIGHT,
    ParameterLayout,
    log_weight_jacobian,
)
from oldpf_td.modules.resampling import Resampler
from oldpf_td.objectives import OnlineELBOLoss
from oldpf_td.online import OnlineLearner
from oldpf_td.optim import make_optimizer

F64 = torch.float64
LEARN = ("transition", "process_noise", "observation_noise")


def _params(lgssm) -> LGSSMParams:
    return lgssm(2, 2)


def _filter(
    params: LGSSMParams,
    num_particles: int,
    ess_threshold: float = 1.0,
    ensemble_size: int | None = None,
    defensive: bool = False,
) -> ParticleFilter:
    dynamics, measurement = linear_gaussian_models(
        params, ensemble_size, learn=LEARN, noise_parameterisation="log"
    )
    dynamics, measurement = dynamics.double(), measurement.double()
    proposal = None
    if defensive:
        broad = IndependentGaussian(torch.zeros(2, dtype=F64), torch.full((2,), 5.0, dtype=F64))
        proposal = MixtureProposal(TransitionProposal(dynamics), broad, fraction=0.2)
    prior = GaussianPrior(params.initial_mean, params.initial_cov).double()
    return build_filter(
        dynamics=dynamics,
        measurement=measurement,
        prior=prior,
        num_particles=num_particles,
        proposal=proposal,
        ess_threshold=ess_threshold,
    )


def _learned(pf: ParticleFilter) -> list[torch.Tensor]:
    return [p for p in pf.parameters() if p.requires_grad]


def _flat(gradients) -> torch.Tensor:
    return torch.cat([g.reshape(-1) for g in gradients])


def _windowed(loss: OnlineELBOLoss, y: torch.Tensor, length: int, seed: int) -> list[torch.Tensor]:
    """The window gradients of ``loss``, summed up to the end of each window (fixed parameters)."""
    learned = _learned(loss.particle_filter)
    generator = torch.Generator().manual_seed(seed)
    particles, total, sums = None, 0.0, []
    for start in range(0, y.shape[1], length):
        window = TensorDict({"observation": y[:, start : start + length]}, [y.shape[0], length])
        out = loss(window, particles, generator=generator)
        total = total + _flat(torch.autograd.grad(-out["loss_elbo"], learned))
        particles = out["particles"]
        assert torch.isfinite(
            particles[SCORE_LOG_WEIGHT] if SCORE_LOG_WEIGHT in particles.keys() else total
        ).all()
        sums.append(total)
    return sums


CASES = {
    "every step": {},
    "adaptive, missing rows": {"ess_threshold": 0.5, "missing": True},
    "defensive mixture, adaptive": {"ess_threshold": 0.5, "defensive": True},
    "ensemble of 2, adaptive": {"ess_threshold": 0.5, "ensemble_size": 2},
}


@pytest.mark.parametrize("case", list(CASES))
def test_the_windows_add_up_to_the_marginal_gradient_of_the_whole_history(lgssm, case) -> None:
    options = dict(CASES[case])
    missing = options.pop("missing", False)
    params = _params(lgssm)
    pf = _filter(params, 40, **options)
    if options.get("ensemble_size"):
        with torch.no_grad():  # members that differ
            for p in _learned(pf):
                p[1].add_(0.1)
    y = simulate_lgssm(params, 4, 30, generator=torch.Generator().manual_seed(1))["observation"]
    if missing:
        y[1, 9:12] = float("nan")  # across a window boundary
        y[2, 20] = float("nan")  # a window's first step
    members = options.get("ensemble_size")
    whole = OnlineELBOLoss(pf, members, resampling_gradient="marginal")
    out = whole(TensorDict({"observation": y}, [4, 30]), generator=torch.Generator().manual_seed(5))
    expected = _flat(torch.autograd.grad(-out["loss_elbo"], _learned(pf)))
    recursive = OnlineELBOLoss(pf, members, resampling_gradient="recursive")
    summed = _windowed(recursive, y, 10, seed=5)[-1]
    truncated = _windowed(OnlineELBOLoss(pf, members, resampling_gradient="marginal"), y, 10, seed=5)[-1]
    assert torch.isfinite(expected).all()
    # Float64 rounding over 30 steps: measured below 1e-14; the truncation differs by order 1.
    torch.testing.assert_close(summed, expected, rtol=1e-9, atol=1e-9)
    assert (truncated - expected).norm() > 0.05 * expected.norm()


def _kalman_scores(pf: ParticleFilter, params: LGSSMParams, y: torch.Tensor, ends) -> list[torch.Tensor]:
    """Autograd through the Kalman log-likelihood of ``y[:, :t]`` (the library's convention:
    the prior is on ``x_0``, ``y_1`` is weighed at ``x_1``) for the filter's parameters."""
    dynamics, measurement = pf.step.module["propose"].dynamics, pf.step.module["likelihood"].measurement
    scores = []
    for end in ends:
        model = LGSSMParams(
            transition=dynamics.mean_map.layer.weight,
            transition_cov=torch.diag_embed(dynamics.noise.member_log_scale()[0].mul(2.0).exp()),
            emission=params.emission,
            emission_cov=torch.diag_embed(measurement.noise.member_log_scale()[0].mul(2.0).exp()),
            initial_mean=params.initial_mean,
            initial_cov=params.initial_cov,
        )
        log_likelihood = kalman_filter(model, y[:, :end]).log_likelihood.sum()
        scores.append(_flat(torch.autograd.grad(log_likelihood, _learned(pf))))
    return scores


def _errors(estimate: torch.Tensor, exact: torch.Tensor) -> tuple[float, float]:
    cosine = torch.nn.functional.cosine_similarity(estimate, exact, 0).item()
    return cosine, ((estimate - exact).norm() / exact.norm()).item()


def test_the_recursive_score_approaches_the_kalman_score_and_the_truncated_one_does_not(lgssm) -> None:
    """16 filters (N = 100, resampling every step) on one series of 60 steps, windows of 10.

    Measured over seeds 0-7 (the spread of the Monte Carlo error): ``recursive`` at t = 20 has
    cosine >= 0.967 and relative error 0.13 +- 0.06 (max 0.26), at t = 40 and 60 cosine >= 0.99
    and relative error 0.08-0.11 +- 0.03 (max 0.14); ``marginal`` at t = 20 has relative error
    0.53 +- 0.02 and at t = 40 0.30 +- 0.02 (truncation, not noise). The bounds sit about three
    standard deviations from the ``recursive`` means and five or more from ``marginal``'s.
    """
    params = _params(lgssm)
    pf = _filter(params, 100)
    y = simulate_lgssm(params, 1, 60, generator=torch.Generator().manual_seed(1))["observation"]
    y = y.expand(16, -1, -1)
    exact = _kalman_scores(pf, params, y[:1], (20, 40, 60))
    full = _windowed(OnlineELBOLoss(pf, resampling_gradient="recursive"), y, 10, seed=0)
    truncated = _windowed(OnlineELBOLoss(pf, resampling_gradient="marginal"), y, 10, seed=0)
    bounds = {20: (0.95, 0.32), 40: (0.97, 0.2), 60: (0.97, 0.2)}
    for (end, (min_cosine, max_error)), reference in zip(bounds.items(), exact, strict=True):
        cosine, error = _errors(full[end // 10 - 1], reference)
        assert cosine >= min_cosine and error <= max_error, (end, cosine, error)
    assert _errors(truncated[1], exact[0])[1] >= 0.43
    assert _errors(truncated[3], exact[1])[1] >= 0.22


@pytest.mark.parametrize("method", ["forward", "reverse"])
def test_the_jacobian_is_that_of_a_loop_of_reverse_passes_member_by_member(lgssm, method) -> None:
    params = _params(lgssm)
    pf = _filter(params, 6, 0.5, ensemble_size=2)
    y = simulate_lgssm(params, 2, 4, generator=torch.Generator().manual_seed(2))["observation"]
    with torch.no_grad():
        for p in _learned(pf):
            p[1].mul_(0.9)
    with resampling_gradient_mode("marginal"):
        _, final = pf(TensorDict({"observation": y}, [2, 4]))
    layout = ParameterLayout(_learned(pf), 2)
    outputs = [final["log_weight"], final["cloud_log_weight"]]
    assert all(output.requires_grad for output in outputs)
    for output, jacobian in zip(outputs, log_weight_jacobian(outputs, layout, method), strict=True):
        for b, i in itertools.product(range(2), range(6)):
            rows = torch.autograd.grad(output[b, i], layout.parameters, retain_graph=True, allow_unused=True)
            rows = [torch.zeros_like(p) if g is None else g for p, g in zip(layout.parameters, rows)]
            torch.testing.assert_close(jacobian[b, i], _flat(g[b] for g in rows), rtol=1e-10, atol=1e-12)
            assert not _flat(g[1 - b] for g in rows).any(), "a row depends on its own member only"


def test_ensemble_rows_equal_the_single_member_runs(lgssm) -> None:
    """Member k's rows (draws shared by the batch through one generator) are those of a filter
    with member k's parameters alone: particles, weights and carried scores."""
    params = _params(lgssm)
    ensemble = _filter(params, 20, 0.5, ensemble_size=2)
    with torch.no_grad():
        for p in _learned(ensemble):
            p[1].mul_(0.8)
    y = simulate_lgssm(params, 2, 20, generator=torch.Generator().manual_seed(3))["observation"]
    finals = {}
    for name, pf, members in [("ensemble", ensemble, 2)] + [
        (f"member {k}", _single(params, ensemble, k), None) for k in range(2)
    ]:
        loss, particles = OnlineELBOLoss(pf, members, resampling_gradient="recursive"), None
        generator = torch.Generator().manual_seed(7)
        for start in (0, 10):
            window = TensorDict({"observation": y[:, start : start + 10]}, [2, 10])
            particles = loss(window, particles, generator=generator)["particles"]
        finals[name] = particles
    for k in range(2):
        for key in ("x", "log_weight", SCORE_LOG_WEIGHT, SCORE_CLOUD_LOG_WEIGHT):
            torch.testing.assert_close(
                finals["ensemble"][key][k], finals[f"member {k}"][key][k], rtol=1e-9, atol=1e-11
            )


def _single(params: LGSSMParams, ensemble: ParticleFilter, member: int) -> ParticleFilter:
    pf = _filter(params, 20, 0.5)
    with torch.no_grad():
        for p, q in zip(_learned(pf), _learned(ensemble), strict=True):
            p.copy_(q[member])
    return pf


def _learner(params: LGSSMParams, path) -> OnlineLearner:
    pf = _filter(params, 16, 0.5)
    return OnlineLearner(
        pf,
        "ol_dpf",
        make_optimizer(pf.parameters(), "adam", lr=0.01),
        window_length=10,
        checkpoint_path=path,
        checkpoint_every=1,
        elbo_options={"resampling_gradient": "recursive"},
    )


def test_a_resumed_run_is_the_uninterrupted_run_to_the_bit(lgssm, tmp_path) -> None:
    params = _params(lgssm)
    stream = simulate_lgssm(params, 2, 40, generator=torch.Generator().manual_seed(4))
    torch.manual_seed(1)
    reference_learner = _learner(params, None)
    reference = reference_learner.run(stream)
    path = tmp_path / "run.pt"
    torch.manual_seed(1)
    _learner(params, path).run(stream, stop_after=2)
    torch.manual_seed(12345)  # resumed: the RNG state is the checkpoint's
    learner = _learner(params, path)
    resumed = learner.run(stream, resume=True)
    assert torch.equal(reference.errors, resumed.errors) and torch.equal(reference.evidence, resumed.evidence)
    assert set(resumed.particles.keys()) >= {SCORE_LOG_WEIGHT, SCORE_CLOUD_LOG_WEIGHT}
    for key in resumed.particles.keys():
        assert torch.equal(reference.particles[key], resumed.particles[key]), key
    for p, q in zip(reference_learner.particle_filter.parameters(), learner.particle_filter.parameters()):
        assert torch.equal(p, q)


def test_what_the_recursive_score_cannot_differentiate_is_refused_by_name(lgssm) -> None:
    params = _params(lgssm)
    pf = _filter(params, 8)
    dynamics, measurement = pf.step.module["propose"].dynamics, pf.step.module["likelihood"].measurement
    prior = GaussianPrior(params.initial_mean, params.initial_cov).double()

    def with_resampler(resampler: Resampler) -> ParticleFilter:
        return build_filter(
            dynamics=dynamics, measurement=measurement, prior=prior, num_particles=8, resampler=resampler
        )

    with pytest.raises(ValueError, match="resampling_gradient='recursive' needs ancestor indices"):
        OnlineELBOLoss(with_resampler(Resampler("ot")), resampling_gradient="recursive")
    with pytest.raises(ValueError, match="'recursive' does not support soft resampling"):
        OnlineELBOLoss(
            with_resampler(Resampler("systematic", soft_alpha=0.5)), resampling_gradient="recursive"
        )

    class NoDensity(torch.nn.Module):
        state_dim = 2

        def sample(self, x_prev: torch.Tensor) -> torch.Tensor:
            return x_prev

    no_density = build_filter(dynamics=NoDensity(), measurement=measurement, prior=prior, num_particles=8)
    with pytest.raises(
        TypeError, match="dynamics NoDensity has no log_prob method, which resampling_gradient='recursive'"
    ):
        OnlineELBOLoss(no_density, resampling_gradient="recursive")
    shared = torch.nn.Parameter(torch.zeros(3))
    expected = r"parameter '{}' has shape \(3,\), expected a leading dimension 2"
    with pytest.raises(ValueError, match=expected.format(0)):
        ParameterLayout([shared], ensemble_size=2)
    ensemble = _filter(params, 8, ensemble_size=2)
    ensemble.register_parameter("shared", shared)
    with pytest.raises(ValueError, match=expected.format("shared")):
        OnlineELBOLoss(ensemble, 2, resampling_gradient="recursive")
    loss = OnlineELBOLoss(pf, resampling_gradient="recursive")
    window = TensorDict({"observation": torch.zeros(2, 3, 2, dtype=F64)}, [2, 3])
    particles = loss(window)["particles"]
    particles[SCORE_LOG_WEIGHT] = particles[SCORE_LOG_WEIGHT][..., :3]
    with pytest.raises(ValueError, match=r"'score_log_weight': expected shape \(2, 8, 8\)"):
        loss(window, particles)


def test_the_filter_config_selects_the_recursive_score() -> None:
    assert elbo_options(FilterConfig(resampling_gradient="recursive"))["resampling_gradient"] == "recursive"
    with pytest.raises(ValueError, match=r"filter\.resampling_gradient=recursive needs ancestor indices"):
        resampling_gradient(FilterConfig(resampler="ot", resampling_gradient="recursive"))
