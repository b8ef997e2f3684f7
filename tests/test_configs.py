"""Tests of the hydra configurations, the experiment runner and the loggers.

``configs/online_tracking.yaml`` and ``configs/online_lgssm.yaml`` are composed with
hydra's compose API and run end to end on tiny settings through
:func:`oldpf_td.experiments.runner.run_experiment`; the CSV and (offline) wandb loggers
must write their files; and the example script runs as a subprocess, once as a
single run and once as a two-seed multirun (both launched together, to share the
start-up cost).
"""

from __future__ import annotations

import json
import math
import os
import subprocess
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf
from run_scripts import run_together

from oldpf_td.checkpoints import SetupMismatchError
from oldpf_td.data.lgssm import lgssm_params, simulate_lgssm
from oldpf_td.experiments import filters_from_config, registry, run_pretraining, runner
from oldpf_td.experiments.filters_from_config import elbo_options, make_filter
from oldpf_td.experiments.runner import PAPER_METHODS, observation_norm, run_experiment
from oldpf_td.experiments.tasks.tracking.simulator import simulate_tracking, tracking_params
from oldpf_td.loggers import LOGGER_KINDS, close_logger, make_logger
from oldpf_td.online import LearningOptions, OnlineLearner
from oldpf_td.optim import NonFiniteError

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"
TINY = [
    "steps=40",
    "pretrain.trajectories=20",
    "pretrain.length=10",
    "num_particles=20",
    "online.window_length=10",
    "runtime.progress=false",
]
EXPERIMENTS = {"online_tracking": ["setup=generic"], "online_lgssm": ["experiment.d=2"]}


def _compose(name: str, overrides: list[str] | None = None):
    with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"):
        return compose(name, overrides=overrides or [])


# --- composition -------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["online_tracking", "online_lgssm", "reproduce"])
def test_the_experiments_resample_every_step_whatever_the_librarys_default(name) -> None:
    """The paper's setting (ESS threshold 1: every step) is the experiments' own config; the
    library's default (0.5, adaptive) does not reach them (issue 37, item 7)."""
    from oldpf_td import Resampler, build_filter
    from oldpf_td.modules.linear_gaussian import identity_measurement, random_walk_dynamics
    from oldpf_td.modules.priors import GaussianPrior

    cfg = _compose(name)
    assert cfg.filter.ess_threshold == 1.0
    pf = build_filter(
        dynamics=random_walk_dynamics(1),
        measurement=identity_measurement(1),
        prior=GaussianPrior(torch.zeros(1), torch.eye(1)),
        num_particles=4,
    )
    assert pf.step.module["resample"].ess_threshold == Resampler().ess_threshold == 0.5


def test_tracking_config_defaults() -> None:
    cfg = _compose("online_tracking")
    assert cfg.experiment.name == "tracking"
    assert list(cfg.methods) == list(PAPER_METHODS)
    assert cfg.online.window_length == 10 and cfg.num_particles == 1000 and cfg.steps == 5000
    assert cfg.optimizer.name == "adamw"
    assert cfg.optimizer.lr == cfg.experiment.lr == 0.005  # interpolated from the experiment
    assert cfg.logger.kind in LOGGER_KINDS
    assert cfg.filter.resampler == "systematic"
    # The default knows the sensor's form and the kinematics with the turn in the state, defends
    # against a lost cloud and learns the dynamics' noise.
    assert cfg.filter.measurement == "known" and cfg.filter.proposal == "bootstrap"
    assert cfg.filter.dynamics == "turn_state"
    assert cfg.filter.resampling_gradient == "stop_gradient" and cfg.online.width_search.enabled
    assert cfg.filter.defensive_fraction == 0.1 and list(cfg.online.learn) == ["dynamics"]
    assert cfg.pretrain.profile == "converged" and cfg.pretrain.objective == "likelihood"
    sensor = _compose("online_tracking", ["setup=sensor"])  # generic flow dynamics, 100 particles
    assert sensor.filter.dynamics == "flow" and sensor.num_particles == 100
    assert sensor.filter.measurement == "known" and list(sensor.online.learn) == ["dynamics"]
    assert sensor.filter.resampling_gradient == "values" and not sensor.online.width_search.enabled
    generic = _compose("online_tracking", ["setup=generic"])  # the paper's NF-DPF, one override away
    assert generic.filter.measurement == "flow" and generic.filter.proposal == "flow"
    assert generic.filter.defensive_fraction is None and generic.pretrain.profile == "paper"
    assert list(generic.online.learn) == ["dynamics", "proposal", "measurement"]


def test_lgssm_config_defaults_and_overrides() -> None:
    cfg = _compose("online_lgssm", ["experiment.d=5", "experiment.variant=paper", "optimizer=adam"])
    assert cfg.experiment.name == "lgssm" and cfg.experiment.d == 5 and cfg.experiment.variant == "paper"
    assert cfg.optimizer.name == "adam" and cfg.optimizer.lr == 0.002
    assert "weight_decay" not in cfg.optimizer
    resolved = OmegaConf.to_container(cfg, resolve=True)  # every interpolation resolves
    assert resolved["optimizer"]["lr"] == 0.002


@pytest.mark.parametrize("kind", ["csv", "none", "wandb", "tensorboard"])
def test_logger_group(kind: str) -> None:
    assert _compose("online_tracking", [f"logger={kind}"]).logger.kind == kind


# --- run_experiment on tiny settings ---------------------------------------------------------


def _check_results(results: dict, steps: int = 40, window: int = 10) -> None:
    assert list(results) == list(PAPER_METHODS)
    for method, r in results.items():
        for key in ("rmse", "rmse_std", "rmse_final", "ess", "wall_time", "pretrain_loss"):
            assert math.isfinite(r[key]), (method, key, r[key])
        assert r["pretrain_losses"][-1] == r["pretrain_loss"]
        assert r["rmse"] > 0 and r["rmse_std"] >= 0 and r["ess"] >= 1
        assert r["errors"].shape == (1, steps)
        assert torch.isfinite(r["errors"]).all()
        assert r["rmse"] == pytest.approx(r["errors"].mean().item(), rel=1e-5)  # pooled over all steps
        assert len(r["metrics"]) == steps // window
    # the methods start from the same pre-trained filter, data and seed, and the first
    # window's estimates precede any update: identical for the three methods
    first = [r["errors"][:, :window] for r in results.values()]
    assert all(torch.equal(first[0], other) for other in first[1:])
    # afterwards the learning methods differ from the frozen filter
    assert not torch.equal(results["pretrained"]["errors"], results["ol_dpf"]["errors"])
    assert not torch.equal(results["pretrained"]["errors"], results["oracle"]["errors"])


@pytest.mark.parametrize("name", list(EXPERIMENTS))
def test_run_experiment_with_csv_logger(tmp_path, name: str) -> None:
    cfg = _compose(name, [*TINY, *EXPERIMENTS[name], "logger=csv"])
    config = OmegaConf.to_container(cfg, resolve=True)
    logger = make_logger("csv", "tiny", tmp_path, config=config)
    try:
        results = run_experiment(cfg, logger)
    finally:
        close_logger(logger)
    _check_results(results)
    scalars = tmp_path / "tiny" / "scalars"
    assert (scalars / "pretrain" / "loss.csv").exists()
    for method in PAPER_METHODS:
        rows = (scalars / method / "rmse.csv").read_text().strip().splitlines()
        assert len(rows) == 4  # one per window
        steps, values = zip(*(row.split(",") for row in rows), strict=True)
        assert [int(s) for s in steps] == [0, 1, 2, 3]
        expected = [m["rmse"] for m in results[method]["metrics"]]
        assert [float(v) for v in values] == pytest.approx(expected, rel=1e-5)
    assert (scalars / "ol_dpf" / "loss.csv").exists() and (scalars / "oracle" / "grad_norm.csv").exists()


def test_run_experiment_is_reproducible() -> None:
    cfg = _compose("online_lgssm", [*TINY, "experiment.d=2", "logger=none", "methods=[ol_dpf]", "steps=20"])
    first = run_experiment(cfg)["ol_dpf"]["errors"]
    second = run_experiment(cfg)["ol_dpf"]["errors"]
    assert torch.equal(first, second)
    other = _compose(
        "online_lgssm", [*TINY, "experiment.d=2", "logger=none", "methods=[ol_dpf]", "steps=20", "seed=1"]
    )
    assert not torch.equal(first, run_experiment(other)["ol_dpf"]["errors"])


def test_draw_seed_changes_the_filters_draws_and_not_the_data() -> None:
    """``runtime.draw_seed`` seeds the online filters' draws alone: its default is the seed + 1 (the
    same run to the bit); another value keeps the stream and pre-training and changes the
    errors."""
    base = [*TINY, "experiment.d=2", "logger=none", "methods=[pretrained]", "steps=20"]
    first = run_experiment(_compose("online_lgssm", base))
    same = run_experiment(_compose("online_lgssm", [*base, "runtime.draw_seed=1"]))
    other = run_experiment(_compose("online_lgssm", [*base, "runtime.draw_seed=5"]))
    assert torch.equal(first["pretrained"]["errors"], same["pretrained"]["errors"])
    assert first["pretrained"]["pretrain_losses"] == other["pretrained"]["pretrain_losses"]
    assert not torch.equal(first["pretrained"]["errors"], other["pretrained"]["errors"])


def test_a_non_finite_method_is_recorded_when_asked(monkeypatch) -> None:
    original = runner.OnlineLearner.run

    def failing_run(self, *args, **kwargs):
        if self.method == "ol_dpf":
            raise NonFiniteError("non-finite loss at window 3 (ol_dpf); the update was not applied")
        return original(self, *args, **kwargs)

    monkeypatch.setattr(runner.OnlineLearner, "run", failing_run)
    cfg = _compose("online_lgssm", [*TINY, "experiment.d=2", "logger=none", "steps=20"])
    with pytest.raises(NonFiniteError, match="window 3"):
        run_experiment(cfg)
    cfg.runtime.record_nonfinite = True
    results = run_experiment(cfg)
    assert results["ol_dpf"]["stopped"].startswith("non-finite loss at window 3 (ol_dpf)")
    assert torch.isfinite(results["oracle"]["errors"]).all()


def test_known_tracking_measurement_runs_several_seeds_in_one_pass() -> None:
    overrides = [*TINY, "logger=none", "filter.measurement=known", "seeds=[0,1]", "methods=[ol_dpf]"]
    results = run_experiment(_compose("online_tracking", overrides))
    assert results["ol_dpf"]["errors"].shape == (2, 40)
    assert torch.isfinite(results["ol_dpf"]["errors"]).all()


def test_a_method_registered_from_outside_runs_from_a_config(monkeypatch) -> None:
    """A method added with ``register_method`` (the oracle's loss under a new name) runs from
    ``methods=[...]`` and, from the same start and draws, gives the oracle's errors exactly."""
    from oldpf_td import methods

    monkeypatch.setattr(methods, "_REGISTRY", dict(methods._REGISTRY))  # registered for this test only
    oracle_loss = methods.get_method("oracle").make_loss
    methods.register_method(methods.Method("toy_supervised", oracle_loss, needs=("state",)))
    overrides = [*TINY, "experiment.d=2", "logger=none", "steps=20", "methods=[oracle,toy_supervised]"]
    results = run_experiment(_compose("online_lgssm", overrides))
    assert torch.equal(results["toy_supervised"]["errors"], results["oracle"]["errors"])
    with pytest.raises(ValueError, match="unknown method 'no_such_method'"):
        run_experiment(_compose("online_lgssm", [*overrides[:-1], "methods=[no_such_method]"]))


def test_online_lr_changes_online_learning_only() -> None:
    overrides = [*TINY, "experiment.d=2", "logger=none", "methods=[pretrained,ol_dpf]", "steps=20"]
    base = run_experiment(_compose("online_lgssm", overrides))
    faster = run_experiment(_compose("online_lgssm", [*overrides, "online.lr=0.05"]))
    assert faster["ol_dpf"]["pretrain_losses"] == base["ol_dpf"]["pretrain_losses"]
    assert torch.equal(faster["pretrained"]["errors"], base["pretrained"]["errors"])
    assert not torch.equal(faster["ol_dpf"]["errors"], base["ol_dpf"]["errors"])
    with pytest.raises(ValueError, match=r"online\.lr must be positive"):
        run_experiment(_compose("online_lgssm", [*overrides, "online.lr=0.0"]))


def test_online_beta2_changes_online_learning_only(monkeypatch) -> None:
    overrides = [*TINY, "experiment.d=2", "logger=none", "methods=[pretrained,ol_dpf]", "steps=20"]
    seen = []
    original = runner.OnlineLearner.__init__

    def recording_init(self, particle_filter, method, optimizer, *args, **kwargs):
        if optimizer is not None:
            seen.append(optimizer.param_groups[0]["betas"])
        original(self, particle_filter, method, optimizer, *args, **kwargs)

    base = run_experiment(_compose("online_lgssm", overrides))
    monkeypatch.setattr(runner.OnlineLearner, "__init__", recording_init)
    shorter = run_experiment(_compose("online_lgssm", [*overrides, "online.beta2=0.9"]))
    assert seen == [(0.9, 0.9)]  # ol_dpf learns with it; the frozen method has no optimiser
    assert shorter["ol_dpf"]["pretrain_losses"] == base["ol_dpf"]["pretrain_losses"]
    assert torch.equal(shorter["pretrained"]["errors"], base["pretrained"]["errors"])
    assert not torch.equal(shorter["ol_dpf"]["errors"], base["ol_dpf"]["errors"])
    with pytest.raises(ValueError, match=r"online.beta2 must be in \[0, 1\)"):
        run_experiment(_compose("online_lgssm", [*overrides, "online.beta2=1.0"]))


def test_anchor_rate_reaches_the_learning_methods() -> None:
    """``study.anchor_rate`` (a ParameterAnchor plug-in of the learner): at 1 ``ol_dpf`` filters as
    the frozen filter does, at 0 it does not; a rate outside [0, 1] is refused."""
    overrides = [*TINY, "experiment.d=2", "logger=none", "steps=20", "methods=[pretrained,ol_dpf]"]
    free = run_experiment(_compose("online_lgssm", overrides))
    held = run_experiment(_compose("online_lgssm", [*overrides, "study.anchor_rate=1.0"]))
    assert torch.equal(held["ol_dpf"]["errors"], held["pretrained"]["errors"])
    assert not torch.equal(free["ol_dpf"]["errors"], free["pretrained"]["errors"])
    with pytest.raises(ValueError, match=r"anchor_rate must be in \[0, 1\]"):
        run_experiment(_compose("online_lgssm", [*overrides, "study.anchor_rate=1.5"]))


def test_replay_weight_reaches_the_learning_methods_only() -> None:
    overrides = [*TINY, "experiment.d=2", "logger=none", "seeds=[0,1]", "steps=20"]
    base = run_experiment(_compose("online_lgssm", [*overrides, "methods=[pretrained,ol_dpf]"]))
    replayed = run_experiment(
        _compose(
            "online_lgssm", [*overrides, "methods=[pretrained,ol_dpf,replay]", "study.replay.weight=2.0"]
        )
    )
    assert torch.equal(replayed["pretrained"]["errors"], base["pretrained"]["errors"])
    assert not torch.equal(replayed["ol_dpf"]["errors"], base["ol_dpf"]["errors"])
    for method in ("ol_dpf", "replay"):
        losses = [m["replay_loss"] for m in replayed[method]["metrics"]]
        assert len(losses) == 2 and all(math.isfinite(v) and v > 0 for v in losses)
    assert "replay_loss" not in replayed["pretrained"]["metrics"][0]
    with pytest.raises(ValueError, match="method 'replay' needs replay trajectories"):
        run_experiment(_compose("online_lgssm", [*overrides, "methods=[replay]"]))
    cfg = _compose("online_lgssm", [*overrides, "study.replay.weight=1.0"])
    data = registry.experiment_data(cfg, [0, 1])
    with pytest.raises(ValueError, match="not supported with method 'ol_dpf_starts'"):
        runner.pretrain_replay(cfg, data, "ol_dpf_starts", 0)


def test_a_method_starts_from_the_pretrained_state_whatever_ran_before() -> None:
    """Each method starts from the pre-trained parameters and optimiser state: the oracle's run
    is the same alone and after ``ol_dpf`` (whose Adam steps must not leak into it)."""
    overrides = [*TINY, "experiment.d=2", "logger=none", "steps=30"]
    alone = run_experiment(_compose("online_lgssm", [*overrides, "methods=[oracle]"]))
    after = run_experiment(_compose("online_lgssm", [*overrides, "methods=[ol_dpf,oracle]"]))
    assert torch.equal(alone["oracle"]["errors"], after["oracle"]["errors"])


def test_oracle_learn_sets_the_oracles_components_only(monkeypatch) -> None:
    overrides = [*TINY, "experiment.d=2", "logger=none", "methods=[ol_dpf,oracle]", "steps=20"]
    seen = []
    original = runner.frozen_components

    def recording(particle_filter, learn):
        seen.append(list(learn))
        return original(particle_filter, learn)

    monkeypatch.setattr(runner, "frozen_components", recording)  # the online methods
    monkeypatch.setattr(run_pretraining, "frozen_components", recording)  # pre-training
    run_experiment(_compose("online_lgssm", [*overrides, "online.learn=[measurement]"]))
    run_experiment(
        _compose(
            "online_lgssm",
            [*overrides, "online.learn=[measurement]", "online.oracle_learn=[dynamics,proposal]"],
        )
    )
    everything = list(filters_from_config.COMPONENTS)  # pre-training learns them all
    first = [everything, ["measurement"], ["measurement"]]
    assert seen == [*first, everything, ["measurement"], ["dynamics", "proposal"]]
    with pytest.raises(ValueError, match=r"unknown components \['turn'\]"):
        run_experiment(_compose("online_lgssm", [*overrides, "online.oracle_learn=[turn]"]))


def test_pretrain_learn_leaves_the_other_components_at_their_initialisation() -> None:
    cfg = _compose("online_lgssm", [*TINY, "experiment.d=2", "logger=none", "pretrain.learn=[proposal]"])
    trained = run_pretraining.pretrained_filter(cfg).particle_filter
    torch.manual_seed(cfg.seed)  # the draws pretrained_filter makes before pre-training
    data = registry.experiment_data(cfg, [cfg.seed])
    initial = make_filter(data, cfg.filter, cfg.num_particles)
    for name, (module, attribute) in filters_from_config.COMPONENTS.items():
        before = getattr(initial.step.module[module], attribute).parameters()
        after = getattr(trained.step.module[module], attribute).parameters()
        same = all(torch.equal(a, b) for a, b in zip(before, after, strict=True))
        assert same == (name != "proposal"), name
    with pytest.raises(ValueError, match=r"unknown components \['flow'\]"):
        run_pretraining.pretrained_filter(
            _compose("online_lgssm", [*TINY, "experiment.d=2", "pretrain.learn=[flow]"])
        )


@pytest.mark.parametrize("variant", ["code", "paper"])
@pytest.mark.parametrize("name", sorted(EXPERIMENTS))
def test_pretrain_stage_online_simulates_the_online_model_on_the_same_stream(name: str, variant: str) -> None:
    overrides = [*TINY, *EXPERIMENTS[name], f"experiment.variant={variant}", "seeds=[0,1]"]
    protocol = registry.experiment_data(_compose(name, overrides), [0, 1])
    control = registry.experiment_data(_compose(name, [*overrides, "pretrain.stage=online"]), [0, 1])
    assert torch.equal(protocol.stream.get("observation"), control.stream.get("observation"))
    assert torch.equal(protocol.stream.get("state"), control.stream.get("state"))
    # Member 1's pre-training set is the online model's, drawn first from seed 1's generator.
    train = control.pretrain.get("state")[20:]
    assert not torch.equal(train, protocol.pretrain.get("state")[20:])
    if name == "online_tracking":
        expected = simulate_tracking(
            tracking_params("online", variant), 20, 10, generator=torch.Generator().manual_seed(1)
        )
    else:
        expected = simulate_lgssm(
            lgssm_params(2, "online", variant), 20, 10, generator=torch.Generator().manual_seed(1)
        )
    assert torch.equal(train, expected.get("state"))
    with pytest.raises(
        ValueError, match=r"pretrain_stage \(pretrain.stage\) must be one of \['pretrain', 'online'\]"
    ):
        registry.experiment_data(_compose(name, [*overrides, "pretrain.stage=shifted"]), [0])


def test_online_obs_norm_uses_the_filters_own_normaliser_and_refuses_tracking() -> None:
    cfg = _compose("online_lgssm", [*TINY, "experiment.d=2", "logger=none", "seeds=[0,1]"])
    data = registry.experiment_data(cfg, cfg.seeds)
    norm = observation_norm(data, True)
    normaliser = (
        make_filter(data, cfg.filter, cfg.num_particles).step.module["likelihood"].measurement.normaliser
    )
    torch.testing.assert_close(norm.reference_mean.float(), normaliser.shift)
    torch.testing.assert_close(norm.reference_std.float(), normaliser.scale)
    assert observation_norm(data, False) is None
    tracking = _compose("online_tracking", [*TINY, "logger=none", "study.obs_norm=true"])
    with pytest.raises(ValueError, match=r"study\.obs_norm supports the lgssm experiment only"):
        run_experiment(tracking)


def test_filter_soft_alpha_reaches_the_resampler() -> None:
    for override, expected in (([], None), (["filter.soft_alpha=0.5"], 0.5)):
        cfg = _compose("online_lgssm", [*TINY, "experiment.d=2", "logger=none", *override])
        data = registry.experiment_data(cfg, cfg.seed)
        resampler = make_filter(data, cfg.filter, cfg.num_particles).step.module["resample"]
        assert resampler.soft_alpha == expected and resampler.ess_threshold == cfg.filter.ess_threshold


@pytest.mark.parametrize("name", sorted(EXPERIMENTS))
def test_filter_proposal_bootstrap_drops_the_proposal_network(name: str) -> None:
    for kind, bootstrap in (("flow", False), ("bootstrap", True)):
        cfg = _compose(name, [*TINY, *EXPERIMENTS[name], "logger=none", f"filter.proposal={kind}"])
        data = registry.experiment_data(cfg, cfg.seed)
        modules = make_filter(data, cfg.filter, cfg.num_particles).step.module
        assert ("transition" in modules) is not bootstrap
        assert (modules["propose"].proposal is None) is bootstrap
    cfg.filter.proposal = "optimal"
    with pytest.raises(ValueError, match=r"filter\.proposal must be one of"):
        make_filter(data, cfg.filter, cfg.num_particles)


@pytest.mark.parametrize("name", sorted(EXPERIMENTS))
def test_dynamics_linear_init_sets_only_the_dynamics_linear_part(name: str) -> None:
    filters = {}
    for kind in ("identity", "zero"):
        cfg = _compose(
            name, [*TINY, *EXPERIMENTS[name], "logger=none", f"filter.dynamics_linear_init={kind}"]
        )
        data = registry.experiment_data(cfg, cfg.seed)
        torch.manual_seed(0)
        filters[kind] = make_filter(data, cfg.filter, cfg.num_particles)
    key = "step.module.propose.dynamics.mean_map.inner.linear.layer.weight"
    params = {kind: dict(pf.named_parameters()) for kind, pf in filters.items()}
    d = params["zero"][key].shape[-1]
    torch.testing.assert_close(params["identity"][key], torch.eye(d), rtol=0, atol=0)
    torch.testing.assert_close(params["zero"][key], torch.zeros(d, d), rtol=0, atol=0)
    assert params["identity"].keys() == params["zero"].keys()
    for other in params["zero"].keys() - {key}:  # the same random draws for everything else
        torch.testing.assert_close(params["zero"][other], params["identity"][other], rtol=0, atol=0)
    cfg.filter.dynamics_linear_init = "random"
    with pytest.raises(ValueError, match=r"filter\.dynamics_linear_init must be one of"):
        make_filter(data, cfg.filter, cfg.num_particles)
    cfg.filter.dynamics, cfg.filter.measurement, cfg.filter.dynamics_linear_init = "known", "known", "zero"
    with pytest.raises(ValueError, match=r"dynamics_linear_init applies to the generic dynamics"):
        make_filter(data, cfg.filter, cfg.num_particles)


def test_run_experiment_rejects_unknown_names() -> None:
    cfg = _compose("online_lgssm", [*TINY, "logger=none", "methods=[ol_dpf,bogus]"])
    with pytest.raises(ValueError, match="unknown method 'bogus'"):
        run_experiment(cfg)
    cfg = _compose("online_lgssm", [*TINY, "logger=none", "experiment.name=pendulum"])
    with pytest.raises(ValueError, match="unknown experiment 'pendulum'"):
        run_experiment(cfg)


# --- loggers -----------------------------------------------------------------------------------


def test_csv_logger_writes_scalars(tmp_path) -> None:
    logger = make_logger("csv", "run", tmp_path, config={"a": {"b": 1}, "c": [1, 2]})
    logger.log_scalar("ol_dpf/rmse", 1.5, step=0)
    logger.log_scalar("ol_dpf/rmse", 2.5, step=1)
    close_logger(logger)
    assert (tmp_path / "run" / "scalars" / "ol_dpf" / "rmse.csv").read_text().split() == ["0,1.5", "1,2.5"]
    hparams = list((tmp_path / "run").rglob("hparams*"))
    assert hparams and "a.b" in hparams[0].read_text()  # the nested config is flattened


def test_wandb_logger_offline_writes_a_run_folder(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.delenv("WANDB_API_KEY", raising=False)
    logger = make_logger("wandb", "offline-test", tmp_path, config={"seed": 0, "lr": 0.005})
    assert logger is not None
    assert type(logger).__name__ == "WandbLogger"
    for step in range(3):
        logger.log_scalar("ol_dpf/rmse", 1.0 / (step + 1), step=step)
    close_logger(logger)
    runs = sorted((tmp_path / "wandb").glob("offline-run-*"))
    assert len(runs) == 1, list((tmp_path / "wandb").iterdir())
    assert list(runs[0].glob("*.wandb")), "the run's data file is missing"


def test_make_logger_none_and_bogus(tmp_path) -> None:
    assert make_logger("none", "x", tmp_path) is None
    close_logger(None)  # a no-op
    with pytest.raises(ValueError, match="unknown logger 'bogus'"):
        make_logger("bogus", "x", tmp_path)


def test_tensorboard_logger_needs_tensorboard(tmp_path) -> None:
    try:
        import tensorboard  # noqa: F401
    except ImportError:
        with pytest.raises(ImportError, match=r"oldpf_td\[tensorboard\]"):
            make_logger("tensorboard", "x", tmp_path)
    else:
        logger = make_logger("tensorboard", "x", tmp_path)
        logger.log_scalar("a", 1.0, step=0)


# --- the example script, as a single run and as a multirun -----------------------------------


#: The sweep runs its two jobs in parallel processes through hydra's joblib launcher.
JOBLIB = ["hydra/launcher=joblib", "hydra.launcher.n_jobs=2"]


@pytest.fixture(scope="module")
def example_runs(tmp_path_factory) -> dict[str, tuple[subprocess.CompletedProcess, Path]]:
    """Launch the single run and the two-seed multirun together and wait for both."""
    base = tmp_path_factory.mktemp("examples")
    env = {**os.environ, "WANDB_MODE": "offline", "OMP_NUM_THREADS": "1"}
    script = str(ROOT / "examples" / "online_tracking.py")
    commands = {
        "single": ([*TINY, "logger=csv", f"hydra.run.dir={base / 'single'}"], base / "single"),
        "multirun": (
            ["-m", "seed=0,1", *TINY, "logger=none", f"hydra.sweep.dir={base / 'sweep'}", *JOBLIB],
            base / "sweep",
        ),
    }
    done = run_together({name: [script, *args] for name, (args, _) in commands.items()}, base, env, 180)
    return {name: (completed, commands[name][1]) for name, completed in done.items()}


def _check_run_folder(folder: Path) -> dict:
    assert (folder / "rmse.png").stat().st_size > 0
    document = json.loads((folder / "results.json").read_text())
    config = OmegaConf.load(folder / ".hydra" / "config.yaml")
    assert document["seeds"] == [config.seed]
    results = document["methods"]
    assert list(results) == list(PAPER_METHODS)
    for method, summary in results.items():
        assert math.isfinite(summary["rmse"]) and summary["rmse"] > 0, (method, summary)
        # one seed: its pooled RMSE is the only per-seed figure
        assert summary["rmse_per_seed"] == pytest.approx([summary["rmse"]], rel=1e-5)
    baselines = document["baselines"]
    assert sorted(baselines) == [
        "constant_prior_mean",
        "constant_stream_mean*",
        "observation_inversion",
        "reference_N100",
        "reference_N10000",
    ]
    # The constants and the inversion's position error against computations of their own on
    # the run's stream (the inversion's position: the sensor plus the RSS's range along the bearing).
    data = registry.experiment_data(config, [config.seed])
    state, observation = data.stream.get("state")[0], data.stream.get("observation")[0]
    box_centre = (data.prior.low + data.prior.high) / 2
    params = data.params["online"]
    distance = (params.p0 / 10 ** (observation[:, 0] / 10)) ** (1 / params.beta)
    position = torch.tensor(params.sensor) + distance[:, None] * torch.stack(
        [observation[:, 1].cos(), observation[:, 1].sin()], -1
    )
    first_velocity = box_centre[2:4]
    velocity = torch.cat([first_velocity[None], position.diff(dim=0) / params.sampling_period])
    inverted = torch.cat([position, velocity, torch.zeros_like(position[:, :1])], -1)
    expected = {
        "constant_prior_mean": (state - box_centre).norm(dim=-1).mean().item(),
        "constant_stream_mean*": (state - state.mean(0)).norm(dim=-1).mean().item(),
        "observation_inversion": (inverted - state).norm(dim=-1).mean().item(),
    }
    for name, value in expected.items():
        assert baselines[name]["rmse"] == pytest.approx(value, rel=1e-5)
        assert baselines[name]["rmse_per_seed"] == pytest.approx([value], rel=1e-5)
    return results


def test_example_script_single_run(example_runs) -> None:
    completed, folder = example_runs["single"]
    assert completed.returncode == 0, completed.stderr[-3000:]
    results = _check_run_folder(folder)
    for method in PAPER_METHODS:
        row = next(line for line in completed.stdout.splitlines() if line.startswith(f"| {method} |"))
        # The printed ELBO per window is the one results.json records for the method.
        assert row.split("|")[5].strip() == f"{results[method]['log_evidence']:.1f}", row
    assert (folder / ".hydra" / "config.yaml").exists()
    config = OmegaConf.load(folder / ".hydra" / "config.yaml")
    assert config.steps == 40 and config.logger.kind == "csv"
    assert list(folder.glob("logs/*/scalars/ol_dpf/rmse.csv")), "the CSV logger wrote no scalars"


def test_example_script_multirun(example_runs) -> None:
    completed, sweep = example_runs["multirun"]
    assert completed.returncode == 0, completed.stderr[-3000:]
    runs = sorted(p for p in sweep.iterdir() if p.is_dir())
    assert [p.name for p in runs] == ["0", "1"]
    first, second = (_check_run_folder(p) for p in runs)
    assert OmegaConf.load(runs[1] / ".hydra" / "config.yaml").seed == 1
    launcher = OmegaConf.load(runs[0] / ".hydra" / "hydra.yaml").hydra.launcher
    assert launcher._target_.endswith("JoblibLauncher") and launcher.n_jobs == 2
    assert first["pretrained"]["rmse"] != second["pretrained"]["rmse"]  # different seeds, different data


def test_filter_score_gradient_reaches_the_resampler_and_the_loss() -> None:
    score = ["filter.resampler=multinomial", "filter.resampling_gradient=score", "filter.score_horizon=3"]
    cfg = _compose("online_lgssm", [*TINY, "experiment.d=2", "logger=none", *score])
    data = registry.experiment_data(cfg, cfg.seed)
    pf = make_filter(data, cfg.filter, cfg.num_particles)
    assert pf.step.module["resample"].record_ancestor_log_prob
    learner = OnlineLearner(
        pf,
        "ol_dpf",
        torch.optim.Adam(pf.parameters()),
        options=LearningOptions(elbo_options=elbo_options(cfg.filter)),
    )
    assert (learner.loss_module.resampling_gradient, learner.loss_module.score_horizon) == ("score", 3)
    default = _compose("online_lgssm", [*TINY, "experiment.d=2", "logger=none"])
    assert not make_filter(data, default.filter, 10).step.module["resample"].record_ancestor_log_prob
    assert elbo_options(default.filter)["resampling_gradient"] == "values"
    systematic = _compose("online_lgssm", [*TINY, "logger=none", "filter.resampling_gradient=score"])
    with pytest.raises(ValueError, match=r"filter\.resampler in \['multinomial'\]"):
        make_filter(data, systematic.filter, 10)


def test_score_gradient_changes_only_the_learning_method() -> None:
    base = [
        *TINY,
        "experiment.d=2",
        "logger=none",
        "methods=[pretrained,ol_dpf]",
        "filter.resampler=multinomial",
    ]
    runs = {
        gradient: run_experiment(_compose("online_lgssm", [*base, f"filter.resampling_gradient={gradient}"]))
        for gradient in ("values", "score")
    }
    # same pre-training and frozen filter; a different online gradient, still finite
    assert torch.equal(runs["values"]["pretrained"]["errors"], runs["score"]["pretrained"]["errors"])
    assert not torch.equal(runs["values"]["ol_dpf"]["errors"], runs["score"]["ol_dpf"]["errors"])
    assert bool(torch.isfinite(runs["score"]["ol_dpf"]["errors"]).all())


# --- checkpoint_dir: the pre-trained filter saved once ------------------------------------------


def _comparable(result: dict) -> dict:
    """A method's result without its wall times and where the pre-training came from."""
    skip = ("wall_time", "pretrain_wall_time", "pretrain_loaded_from", "errors", "window_evidence", "metrics")
    kept = {k: v for k, v in result.items() if k not in skip}
    kept["metrics"] = [{k: v for k, v in m.items() if k != "wall_time"} for m in result["metrics"]]
    return kept


def test_a_resumed_job_loads_its_pre_training_and_equals_the_uninterrupted_run(tmp_path, monkeypatch) -> None:
    """The job is killed in its third method (oracle, not started) after ``ol_dpf`` stopped at 2 of
    4 windows; its resume does not pre-train (``pretrain`` raises if called), reports the file it
    loaded, and gives the uninterrupted job's results: the oracle, which starts afresh, from the
    loaded pre-trained filter and optimiser."""
    methods = "methods=[pretrained,ol_dpf,oracle]"
    overrides = [*TINY, "experiment.d=2", "logger=none", methods, "runtime.checkpoint_every=1"]
    reference = run_experiment(_compose("online_lgssm", overrides))
    folder = tmp_path / "checkpoints"
    job = [*overrides, f"runtime.checkpoint_dir={folder}"]
    original = runner.OnlineLearner.run

    def killed(self, stream, **kwargs):
        if self.method == "oracle":
            raise KeyboardInterrupt("the job was killed (simulated)")
        return original(self, stream, **kwargs, stop_after=2 if self.method == "ol_dpf" else None)

    monkeypatch.setattr(runner.OnlineLearner, "run", killed)
    with pytest.raises(KeyboardInterrupt):
        run_experiment(_compose("online_lgssm", job))
    assert sorted(p.name for p in folder.iterdir()) == ["ol_dpf.pt", "pretrained.pt", "pretraining.pt"]
    monkeypatch.setattr(runner.OnlineLearner, "run", original)

    def pretrain_again(*args, **kwargs):
        raise AssertionError("pre-training ran again")

    monkeypatch.setattr(run_pretraining, "pretrain", pretrain_again)
    resumed = run_experiment(_compose("online_lgssm", [*job, "runtime.resume=true"]))
    assert list(resumed) == ["pretrained", "ol_dpf", "oracle"]
    for method, result in resumed.items():
        assert result["pretrain_loaded_from"] == str(folder / run_pretraining.PRETRAINED_FILE)
        assert torch.equal(result["errors"], reference[method]["errors"]), method
        assert torch.equal(result["window_evidence"], reference[method]["window_evidence"]), method
        assert _comparable(result) == _comparable(reference[method]), method


def test_a_saved_pre_training_of_another_config_is_refused_by_name(tmp_path) -> None:
    job = [
        *TINY,
        "experiment.d=2",
        "logger=none",
        f"runtime.checkpoint_dir={tmp_path}",
        "runtime.resume=true",
    ]
    run_pretraining.saved_pretraining(_compose("online_lgssm", job))  # nothing saved yet: trains, saves
    other = _compose("online_lgssm", [*job, "pretrain.epochs=2", "num_particles=30", "steps=80"])
    with pytest.raises(SetupMismatchError) as info:
        run_pretraining.saved_pretraining(other)
    lines = str(info.value).splitlines()
    assert lines[0].startswith(f"pre-trained filter {tmp_path / 'pretraining.pt'} was saved with another")
    differences = [line.strip() for line in lines[1:]]
    assert differences == ["num_particles: saved 20, given 30", "pretrain.epochs: saved 1, given 2"]


def test_turn_constants_are_config_keys() -> None:
    """``experiment.online_turn`` sets the online stream's turn constant: at the pre-training
    value the no-shift control's pre-training set is the shifted run's (the same draws under
    the same law); elsewhere the stream, the true-model reference and the inversion follow it."""
    overrides = [*TINY, "logger=none"]
    shifted = registry.experiment_data(_compose("online_tracking", overrides), [0])
    same_law = registry.experiment_data(
        _compose("online_tracking", [*overrides, "experiment.online_turn=5.0", "pretrain.stage=online"]), [0]
    )
    assert shifted.params["online"].a == -5.0 and same_law.params["online"].a == 5.0
    assert torch.equal(same_law.pretrain.get("state"), shifted.pretrain.get("state"))
    assert not torch.equal(same_law.stream.get("state"), shifted.stream.get("state"))
    moved_cfg = _compose("online_tracking", [*overrides, "experiment.pretrain_turn=2.0"])
    moved = registry.experiment_data(moved_cfg, [0])
    assert moved.params["pretrain"].a == 2.0
    assert not torch.equal(moved.pretrain.get("state"), shifted.pretrain.get("state"))
    assert torch.equal(moved.stream.get("state"), shifted.stream.get("state"))


def _beside_generic_dynamics(overrides: list[str], dynamics: str):
    """``(cfg, data, filter, generic)``: the tracking filter with ``filter.dynamics=dynamics`` and
    the generic one (``setup=sensor``'s), each built from the same seed."""
    overrides = ["setup=sensor", *overrides]
    cfg = _compose("online_tracking", [*overrides, f"filter.dynamics={dynamics}"])
    data = registry.experiment_data(cfg, [0])
    torch.manual_seed(0)
    built = make_filter(data, cfg.filter, cfg.num_particles)
    torch.manual_seed(0)
    generic = make_filter(data, _compose("online_tracking", overrides).filter, cfg.num_particles)
    return cfg, data, built, generic


def test_kinematic_dynamics_start_as_the_simulators_move() -> None:
    """``filter.dynamics=kinematic``: the generic flow dynamics around the coordinated-turn
    kinematics. Its mean starts as the simulator's noise-free move (the learned correction
    starts at the identity, up to the mean network's soft bound) and its parameters are the
    generic dynamics' (the same names and shapes: the kinematics add none); other tasks and
    linear starts are refused by name."""
    from oldpf_td.experiments.tasks.tracking.models import KinematicMean
    from oldpf_td.experiments.tasks.tracking.simulator import turn_move

    overrides = [*TINY, "logger=none"]
    cfg, data, kinematic, generic = _beside_generic_dynamics(overrides, "kinematic")
    means = [m for m in kinematic.modules() if isinstance(m, KinematicMean)]
    assert len(means) == 1
    states = data.stream.get("state")[0, :50]
    expected = turn_move(states[:, 4], states[:, :4], data.params["pretrain"].sampling_period)
    torch.testing.assert_close(means[0](states)[:, :4], expected, rtol=1e-3, atol=1e-2)
    shapes = {name: p.shape for name, p in kinematic.named_parameters()}
    renamed = {
        name.replace("mean_map.", "mean_map.learned.", 1): p.shape for name, p in generic.named_parameters()
    }
    assert shapes == renamed
    cfg.filter.dynamics_linear_init = "zero"
    with pytest.raises(
        ValueError, match=r"dynamics_linear_init applies to the generic dynamics \(dynamics=flow\)"
    ):
        make_filter(data, cfg.filter, cfg.num_particles)
    lgssm = _compose("online_lgssm", [*overrides, "experiment.d=2", "filter.dynamics=kinematic"])
    with pytest.raises(ValueError, match=r"filter.dynamics must be one of \['flow', 'known'\] on lgssm"):
        make_filter(registry.experiment_data(lgssm, [0]), lgssm.filter, lgssm.num_particles)


def test_turn_state_setup_moves_like_the_simulator_and_learns_only_its_noise() -> None:
    """``setup=turn_state``: the coordinated-turn kinematics with the turn rate carried, no
    network. The density is exactly the diagonal Gaussian around the simulator's noise-free move
    (``turn_move``, the turn rate kept); the only learned dynamics parameter is the noise's
    log-scale; ``filter.proposal=linearised`` puts the extended-Kalman proposal in the defensive
    mixture, and is refused by name without the Gaussian transition."""
    from oldpf_td.experiments.tasks.tracking.simulator import turn_move
    from oldpf_td.modules.defensive import MixtureProposal
    from oldpf_td.modules.linearised import LinearisedGaussianProposal

    assert _compose("online_tracking", ["setup=turn_state"]).num_particles == 1000
    cfg = _compose("online_tracking", [*TINY, "logger=none", "setup=turn_state"])
    data = registry.experiment_data(cfg, [0])
    pf = make_filter(data, cfg.filter, 7)
    inner = pf.dynamics.dynamics  # the robust transition's own model
    assert [name for name, p in inner.named_parameters() if p.requires_grad] == ["noise.raw"]
    states = data.stream.get("state")[:, :20]
    x_prev, x = states[:, :-1], states[:, 1:]
    moved = torch.cat([turn_move(x_prev[..., 4], x_prev[..., :4], 5.0), x_prev[..., 4:]], -1)
    std = inner.noise.std
    expected = torch.distributions.Normal(moved, std).log_prob(x).sum(-1)
    torch.testing.assert_close(inner.log_prob(x, x_prev), expected, rtol=1e-4, atol=1e-2)
    cfg.filter.proposal = "linearised"
    mixture = make_filter(data, cfg.filter, 7).proposal
    assert isinstance(mixture, MixtureProposal) and isinstance(mixture.main, LinearisedGaussianProposal)
    cfg.filter.dynamics = "flow"
    with pytest.raises(ValueError, match=r"filter\.proposal=linearised needs"):
        make_filter(data, cfg.filter, 7)


def test_invariant_dynamics_move_with_the_state_and_start_where_the_target_is() -> None:
    """``filter.dynamics=invariant``: the generic flow dynamics made translation-invariant.
    Moving the previous state by a displacement moves every draw by it under the same random
    numbers, and leaves the density of the moved pair unchanged; the density is the inner
    flow's of the state relative to the previous position, with the position hidden from it
    (an exact change of variables with a unit Jacobian); at the start the mean keeps the
    position; the parameters are the generic dynamics' (the wrapper adds none)."""
    from oldpf_td.modules.dynamics import TranslationInvariantDynamics

    cfg, data, invariant, generic = _beside_generic_dynamics([*TINY, "logger=none"], "invariant")
    (dynamics,) = [m for m in invariant.modules() if isinstance(m, TranslationInvariantDynamics)]
    shapes = {name.replace("inner.", "", 1): p.shape for name, p in invariant.named_parameters()}
    assert shapes == {name: p.shape for name, p in generic.named_parameters()}
    with torch.no_grad():  # a trained-looking inner model: every parameter moved off its start
        for p in dynamics.parameters():
            p.add_(0.05 * torch.randn_like(p))
    x_prev = data.stream.get("state")[:, :20]
    displacement = torch.tensor([731.0, -412.0, 0.0, 0.0, 0.0])
    torch.manual_seed(1)
    x = dynamics.sample(x_prev)
    torch.manual_seed(1)
    moved = dynamics.sample(x_prev + displacement)
    torch.testing.assert_close(moved, x + displacement, rtol=0, atol=1e-3)
    log_p = dynamics.log_prob(x, x_prev)
    torch.testing.assert_close(dynamics.log_prob(x + displacement, x_prev + displacement), log_p)
    hidden = torch.cat([torch.zeros_like(x_prev[..., :2]), x_prev[..., 2:]], -1)
    relative = x - torch.cat([x_prev[..., :2], torch.zeros_like(x_prev[..., 2:])], -1)
    torch.testing.assert_close(log_p, dynamics.inner.log_prob(relative, hidden))
    start = make_filter(data, cfg.filter, cfg.num_particles)
    (fresh,) = [m for m in start.modules() if isinstance(m, TranslationInvariantDynamics)]
    mean = fresh.inner.mean_map(hidden)
    torch.testing.assert_close(mean, hidden, rtol=1e-3, atol=1e-3)
    with pytest.raises(ValueError, match=r"position_dims must lie in \[1, 4\] for a 5-d state, got 5"):
        TranslationInvariantDynamics(dynamics.inner, 5)


def test_pretraining_calibrates_the_dynamics_inflation_on_held_out_trajectories() -> None:
    """``pretrain.calibrate_inflation=true``: after pre-training each seed's dynamics noise is
    widened by the candidate of highest evidence on the validation trajectories (the choice
    is the argmax of the recorded table, and the noise holds it); the paper's profile, which
    holds nothing out, is refused by name."""
    from oldpf_td.addons.inflation import dynamics_noises
    from oldpf_td.experiments.run_pretraining import pretrained_filter

    overrides = [
        *TINY,
        "logger=none",
        "pretrain.calibrate_inflation=true",
        "pretrain.inflation_factors=[1.0,8.0]",
    ]
    pre = pretrained_filter(_compose("online_tracking", [*overrides, "seeds=[0,1]"]))
    choice = pre.inflation
    assert choice.evidence.shape == (2, 2)
    torch.testing.assert_close(choice.chosen, choice.factors[choice.evidence.argmax(0)])
    for noise in dynamics_noises(pre.particle_filter):
        torch.testing.assert_close(
            noise.log_inflation.flatten(), choice.chosen.log().to(noise.log_inflation.dtype)
        )
    with pytest.raises(ValueError, match=r"pretrain\.calibrate_inflation=true needs held-out trajectories"):
        pretrained_filter(_compose("online_tracking", [*overrides, "pretrain=paper"]))
