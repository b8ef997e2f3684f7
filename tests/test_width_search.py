"""WidthSearch: the dynamics noise's width chosen online by the recent evidence.

The reference is exact: on a linear Gaussian model whose filter proposes with its process noise
shrunk 8 times, the Kalman log-likelihood of the stream, as a function of the noise's scale,
peaks at the truth; the search must climb from 1/8 to within one step (a factor 2) of it.
"""

from __future__ import annotations

import dataclasses

import pytest
import torch

from oldpf_td.addons.inflation import WidthSearch, dynamics_noises
from oldpf_td.data.kalman import kalman_filter
from oldpf_td.data.lgssm import lgssm_params, simulate_lgssm
from oldpf_td.modules.filter import build_filter
from oldpf_td.modules.learned_linear_gaussian import learned_linear_gaussian
from oldpf_td.modules.priors import GaussianPrior
from oldpf_td.online import LearningOptions, OnlineLearner

MEMBERS, STEPS, WINDOW = 2, 400, 10
GRID = [2.0**k / 8 for k in range(7)]  # the scales a search from 1/8 by factors of 2 can reach


def _setting():
    params = lgssm_params(2, "pretrain", "paper")
    stream = simulate_lgssm(params, MEMBERS, STEPS, generator=torch.Generator().manual_seed(4))
    dynamics, measurement = learned_linear_gaussian(params, MEMBERS, learn=["transition"])
    prior = GaussianPrior(params.initial_mean, params.initial_cov)
    pf = build_filter(dynamics=dynamics, measurement=measurement, prior=prior, num_particles=200)
    for noise in dynamics_noises(pf):
        noise.set_inflation(1 / 8)  # far too sharp
    return params, stream, pf


def test_the_kalman_likelihood_peaks_at_the_true_noise_scale() -> None:
    """The reference itself: over the grid, the exact log-likelihood is highest at scale 1."""
    params, stream, _ = _setting()
    scores = []
    for scale in GRID:
        scaled = dataclasses.replace(params, transition_cov=params.transition_cov * scale**2)
        scores.append(kalman_filter(scaled, stream["observation"]).log_likelihood)
    assert (torch.stack(scores).argmax(0) == GRID.index(1.0)).all()


def test_the_search_climbs_to_the_maximum_likelihood_width() -> None:
    """From 1/8 one step a search (every 4 windows, on the last 8), to the Kalman maximum."""
    _, stream, pf = _setting()
    search = WidthSearch(steps=(0.5, 2.0), every=4, history=8)
    optimizer = torch.optim.SGD([p for p in pf.parameters() if p.requires_grad], lr=0.0)  # learns nothing
    learner = OnlineLearner(
        pf,
        "ol_dpf",
        optimizer,
        window_length=WINDOW,
        options=LearningOptions(ensemble_size=MEMBERS),
        plugins=[search],
    )
    run = learner.run(stream.exclude("state"), generator=torch.Generator().manual_seed(0))
    widths = [m["width"] for m in run.metrics]
    assert widths[0] == pytest.approx(1 / 8) and widths[3] == pytest.approx(1 / 8)  # none before window 4
    assert widths[4] == pytest.approx(1 / 4)  # each search moves by one step at most
    # Measured: 1/8, 1/4, 1/2, then 1 from window 12 on, every later search keeping it: the
    # evidence of 80 steps separates a factor 2 by far more than its Monte Carlo error at N = 200.
    assert widths[12:] == pytest.approx([1.0] * (len(widths) - 12))  # the Kalman maximum, held
    assert dynamics_noises(pf)[0].log_inflation.exp().flatten().tolist() == pytest.approx([1.0])


def test_the_search_refuses_what_it_cannot_do() -> None:
    with pytest.raises(ValueError, match="steps: expected positive"):
        WidthSearch(steps=(0.0, 2.0))
    with pytest.raises(ValueError, match="every: expected an integer >= 1"):
        WidthSearch(every=0)
    from oldpf_td.modules.linear_gaussian import identity_measurement, random_walk_dynamics

    pf = build_filter(
        dynamics=random_walk_dynamics(2),
        measurement=identity_measurement(2),
        prior=GaussianPrior(torch.zeros(2), torch.eye(2)),
        num_particles=4,
    )
    with pytest.raises(ValueError, match="no DiagonalGaussianNoise in its dynamics"):
        OnlineLearner(pf, "ol_dpf", torch.optim.SGD(pf.parameters(), lr=0.0), plugins=[WidthSearch()])


def test_the_width_search_runs_from_a_config() -> None:
    """``online.width_search.enabled=true`` gives the learning methods the plug-in: each window records
    its width, a power of 2 times the pre-trained one that only searches change."""
    from pathlib import Path

    from hydra import compose, initialize_config_dir

    from oldpf_td.experiments.runner import run_experiment

    configs = str(Path(__file__).resolve().parents[1] / "configs")
    overrides = ["steps=40", "pretrain.trajectories=20", "pretrain.length=10", "num_particles=20"]
    overrides += ["runtime.progress=false", "logger=none", "methods=[pretrained,ol_dpf]"]
    overrides += [
        "online.width_search.enabled=true",
        "online.width_search.every=2",
        "online.width_search.history=1",
    ]
    with initialize_config_dir(config_dir=configs, version_base="1.3"):
        cfg = compose("online_tracking", overrides=overrides)
    results = run_experiment(cfg)
    widths = torch.tensor([m["width"] for m in results["ol_dpf"]["metrics"]])
    assert "width" not in results["pretrained"]["metrics"][0]
    assert widths[1] == widths[0]  # no search before window 2
    ratios = torch.log2(widths / widths[0])
    torch.testing.assert_close(ratios, ratios.round(), atol=1e-6, rtol=0)
