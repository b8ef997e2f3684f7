"""Tests of OL-DPF from several starts of the turn constant (oldpf_td.addons.multistart and the
``ol_dpf_starts`` method of run_experiment)."""

from __future__ import annotations

from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

from oldpf_td.addons.multistart import widen_to_starts
from oldpf_td.experiments.filters_from_config import make_filter
from oldpf_td.experiments.registry import experiment_data
from oldpf_td.experiments.runner import run_experiment
from oldpf_td.experiments.tasks.tracking.models import TrackingDynamics

CONFIGS = Path(__file__).resolve().parent.parent / "configs"
SMALL = [
    "setup=generic",  # the paper's protocol, with the known forms below
    "logger=none",
    "runtime.progress=false",
    "pretrain.trajectories=20",
    "pretrain.length=10",
    "num_particles=50",
    "filter.measurement=known",
    "filter.dynamics=known",
    "online.lr=0.05",
]


def _config(overrides: list[str]):
    with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"):
        return compose("online_tracking", overrides=[*SMALL, *overrides])


def test_known_dynamics_builds_a_bootstrap_filter_with_only_the_turn_learned() -> None:
    cfg = _config(["steps=20"])
    data = experiment_data(cfg, [0, 1])
    pf = make_filter(data, cfg.filter, cfg.num_particles)
    dynamics = pf.step.module["propose"].dynamics
    assert isinstance(dynamics, TrackingDynamics) and pf.step.module["propose"].proposal is None
    assert [name for name, _ in pf.named_parameters()] == ["step.module.propose.dynamics.a"]
    assert dynamics.a.tolist() == [5.0, 5.0] and dynamics.noise_inflation == cfg.filter.noise_inflation
    flow = _config(["steps=20", "filter.measurement=flow"])
    with pytest.raises(ValueError, match=r"filter\.dynamics=known needs filter\.measurement=known"):
        make_filter(data, flow.filter, 10)


def test_widening_needs_a_learned_turn() -> None:
    cfg = _config(["steps=20", "filter.dynamics=flow"])
    data = experiment_data(cfg, [0])
    generic = make_filter(data, cfg.filter, 10)
    with pytest.raises(ValueError, match="learned turn constant"):
        widen_to_starts(generic, generic, 1, [0.0])


def test_starts_follow_the_true_turn_and_beat_the_frozen_filter() -> None:
    # With the true turn (-5) among the candidates, its ELBO per window is better than the
    # pre-trained turn's (+5) by about 1,800 nats (docs/results/tracking-diagnosis.md), so the
    # selection must follow it in nearly every window after the first few, and the selected
    # errors must be far below the frozen filter's. Seeded; two seeds in one ensemble.
    # The oracle's version (following the lowest past error) runs through the same path; its
    # supervised updates of a lost filter can move the true turn away, so only its form is checked.
    methods = "methods=[pretrained,ol_dpf_starts,oracle_starts]"
    results = run_experiment(_config(["steps=400", "seeds=[0,1]", methods, "study.turn_starts=[-5.0]"]))
    frozen = results["pretrained"]["errors"]
    for method in ("ol_dpf_starts", "oracle_starts"):
        choices, starts = results[method]["choices"], results[method]["errors"]
        assert choices.shape == (2, 40) and choices[:, 0].eq(0).all()
        assert starts.shape == frozen.shape == (2, 400) and bool(starts.isfinite().all())
        # The recorded ELBO per window is the followed candidate's, row g C + choice of seed g.
        candidates = results[method]["candidate_window_evidence"]
        assert candidates.shape == (4, 40)
        followed = results[method]["window_evidence"]
        for g in range(2):
            for k in (0, 7, 39):
                assert followed[g, k] == candidates[2 * g + choices[g, k], k]
        assert results[method]["log_evidence"] == pytest.approx(followed.mean().item(), rel=1e-6)
    choices, starts = results["ol_dpf_starts"]["choices"], results["ol_dpf_starts"]["errors"]
    assert choices[:, 5:].float().mean().item() > 0.9
    assert starts[:, 100:].mean() < 0.5 * frozen[:, 100:].mean()


def test_starts_need_a_list_of_turns() -> None:
    cfg = _config(["steps=20", "methods=[ol_dpf_starts]", "study.turn_starts=[]"])
    with pytest.raises(ValueError, match="turn_starts"):
        run_experiment(cfg)
