"""The ``paris`` resampling gradient (oldpf_td.modules.paris): PaRIS online smoothing of the score.

- Against the exact score: the summed window gradients approach autograd through the Kalman
  log-likelihood of ``y_{1:t}`` at t = 20, 40, 60, as ``recursive`` does (the same target).
- The backward draws follow the backward kernel ``W^j f(x^i | x^j)``.
- ``backward_draws`` is refused where it means nothing, and the filter config selects ``paris``.

The exactness of the windows' sum, ensembles, missing observations, adaptive resampling, the
resume and the refusals shared with ``recursive`` are in ``test_recursive_score.py``.
"""

from __future__ import annotations

import pytest
import torch
from carried_scores import errors, kalman_scores, lgssm_filter, params_of, windowed
from tensordict import TensorDict

from oldpf_td.data.lgssm import simulate_lgssm
from oldpf_td.experiments.config_schema import FilterConfig
from oldpf_td.experiments.filters_from_config import elbo_options
from oldpf_td.modules.components import pairwise_transition_log_prob
from oldpf_td.modules.paris import BackwardSmoothing
from oldpf_td.objectives import OnlineELBOLoss


def test_the_paris_score_approaches_the_kalman_score_as_the_recursive_one_does(lgssm) -> None:
    """16 filters (N = 100, K = 2, resampling every step) on one series of 60 steps, windows of 10.

    Measured over seeds 0-7 of ``windowed``'s generator with the accept-reject backward draws
    (the default here; measured twice, the same figures):
    ``paris`` at t = 20 has cosine >= 0.959 and relative error 0.19 +- 0.05 (max 0.28), at
    t = 40 0.11 +- 0.03 (max 0.16) and at t = 60 0.145 +- 0.03 (max 0.18), cosine >= 0.98 (with
    the exact draws: 0.14 +- 0.04, 0.09 +- 0.02, 0.11 +- 0.02); ``recursive`` 0.13 +- 0.06,
    0.08 +- 0.03, 0.11 +- 0.02. The bounds sit about four standard deviations above the
    ``paris`` means (0.40, 0.25, 0.27); the truncated ``marginal`` is at 0.53 and 0.30 at
    t = 20 and 40 (``test_recursive_score.py``). The two estimators of one score differ by
    their joint Monte Carlo error: relative to the exact score's norm, 0.05-0.18 over the seeds
    at t = 40 and 60 (0.12 +- 0.03); the bound 0.25 sits four standard deviations above.
    """
    params = params_of(lgssm)
    pf = lgssm_filter(params, 100)
    y = simulate_lgssm(params, 1, 60, generator=torch.Generator().manual_seed(1))["observation"]
    y = y.expand(16, -1, -1)
    exact = kalman_scores(pf, params, y[:1], (20, 40, 60))
    paris = windowed(OnlineELBOLoss(pf, resampling_gradient="paris", backward_draws=2), y, 10, seed=0)
    recursive = windowed(OnlineELBOLoss(pf, resampling_gradient="recursive"), y, 10, seed=0)
    bounds = {20: (0.93, 0.40), 40: (0.97, 0.25), 60: (0.97, 0.27)}
    for (end, (min_cosine, max_error)), reference in zip(bounds.items(), exact, strict=True):
        cosine, error = errors(paris[end // 10 - 1], reference)
        assert cosine >= min_cosine and error <= max_error, (end, cosine, error)
    for end in (40, 60):
        difference = (paris[end // 10 - 1] - recursive[end // 10 - 1]).norm() / exact[end // 20 - 1].norm()
        assert difference <= 0.25, (end, difference)


@pytest.mark.parametrize("sampler", ["exact", "rejection"])
def test_the_backward_draws_follow_the_backward_kernel(lgssm, sampler) -> None:
    """4 previous particles with unequal weights, 3 new ones, K = 20,000 draws each: every
    frequency within 5 binomial standard errors (at most 0.018) of ``W^j f(x^i | x^j) / Z^i``.
    The accept-reject sampler leaves some draws to its exact fallback here (a proposal is
    accepted with probability 0.17-0.28 a round, so 4-15% of the draws are pending after its 10
    rounds): both paths are in the count."""
    params = params_of(lgssm)
    dynamics = lgssm_filter(params, 4).step.module["propose"].dynamics
    generator = torch.Generator().manual_seed(0)
    prev_x = torch.randn(1, 4, 2, generator=generator, dtype=torch.float64)
    x = torch.randn(1, 3, 2, generator=generator, dtype=torch.float64)
    prev_log_weight = torch.log_softmax(torch.tensor([[0.0, 1.0, -1.0, 0.5]], dtype=torch.float64), -1)
    smoothing = BackwardSmoothing(dynamics, draws=20_000, sampler=sampler)
    torch.manual_seed(3)
    index = smoothing.backward_indices(x, prev_x, prev_log_weight)
    frequency = torch.nn.functional.one_hot(index, 4).double().mean(2)
    with torch.no_grad():
        expected = torch.softmax(
            pairwise_transition_log_prob(dynamics, x, prev_x) + prev_log_weight[:, None], -1
        )
    error = (expected * (1 - expected) / 20_000).sqrt()
    assert ((frequency - expected).abs() <= 5 * error + 1e-12).all(), (frequency, expected)
    assert expected.min() > 0.001, "each previous particle has 20 draws or more expected"


def test_backward_draws_are_an_option_of_paris_only(lgssm) -> None:
    pf = lgssm_filter(params_of(lgssm), 8)
    with pytest.raises(
        ValueError, match="backward_draws=3 is an option of resampling_gradient='paris', not 'recursive'"
    ):
        OnlineELBOLoss(pf, resampling_gradient="recursive", backward_draws=3)
    with pytest.raises(ValueError, match="backward_draws"):
        OnlineELBOLoss(pf, resampling_gradient="paris", backward_draws=0)
    with pytest.raises(
        ValueError, match="backward_sampler='exact' is an option of resampling_gradient='paris'"
    ):
        OnlineELBOLoss(pf, resampling_gradient="values", backward_sampler="exact")
    with pytest.raises(ValueError, match="backward_sampler: expected one of"):
        OnlineELBOLoss(pf, resampling_gradient="paris", backward_sampler="metropolis")


def test_the_filter_config_selects_paris_with_its_draws(lgssm) -> None:
    options = elbo_options(FilterConfig(resampling_gradient="paris", backward_draws=3))
    loss = OnlineELBOLoss(lgssm_filter(params_of(lgssm), 8), **options)
    assert (loss.resampling_gradient, loss.backward_draws) == ("paris", 3)
    window = TensorDict({"observation": torch.zeros(2, 3, 2, dtype=torch.float64)}, [2, 3])
    assert loss(window)["particles", "score_paris_statistic"].shape == (2, 8, 8)
