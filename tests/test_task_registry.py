"""A task and a method registered from outside the package run from a config (issue 38, item 2).

The toy task is a 1-d random walk observed in Gaussian noise, ``x_t = x_{t-1} + N(0, q^2)``,
``y_t = x_t + N(0, r^2)``, ``x_0 ~ N(0, 1)``: its own simulator and prior, a bootstrap filter
built with the library's :func:`~oldpf_td.build_filter` (the transition's ``A`` learned from
1), the Kalman filter as its exact reference and ``y`` itself as its memoryless inversion. Its
experiment section is a schema stored in hydra's ConfigStore, not a YAML file of the package.
The toy method minimises the same ELBO as ``ol_dpf``, through a factory of its own.

The numbers are checked against independent references: the bootstrap filter's pooled error
against the Kalman filter's on the same stream (a Monte Carlo tolerance), the reference row
against a Kalman filter run here, and the toy method's errors against ``ol_dpf``'s (the same
loss: the same numbers, to the bit).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.core.config_store import ConfigStore
from tensordict import TensorDict

from oldpf_td import (
    FlowDynamics,
    FullGaussianNoise,
    GaussianPrior,
    LGSSMParams,
    LinearMap,
    Method,
    OnlineELBOLoss,
    build_filter,
    kalman_filter,
    linear_gaussian_measurement,
    register_method,
)
from oldpf_td.experiments import Task, get_task, register_task, task_names
from oldpf_td.experiments.cli import run_baseline_errors
from oldpf_td.experiments.registry import TASKS, experiment_data
from oldpf_td.experiments.runner import check_obs_norm_supported, run_experiment

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
TOY, TOY_METHOD = "toy_walk", "toy_elbo"
PARTICLES, STEPS = 200, 400


@dataclass
class ToyExperimentConfig:
    """The toy task's ``experiment`` section (``experiment=toy_walk`` selects it)."""

    name: str = TOY
    variant: str = "code"
    lr: float = 1e-4  # the optimiser's (``${experiment.lr}``): small, the filter stays near the truth
    process_std: float = 0.5
    obs_std: float = 1.0


def toy_params(experiment: Any, stage: str) -> LGSSMParams:
    """The random walk's matrices (the same model in both stages: no shift)."""
    one = torch.ones(1, 1)
    return LGSSMParams(
        transition=one,
        transition_cov=experiment.process_std**2 * one,
        emission=one.clone(),
        emission_cov=experiment.obs_std**2 * one,
        initial_mean=torch.zeros(1),
        initial_cov=one.clone(),
    )


def simulate_walk(
    params: LGSSMParams, trajectories: int, length: int, generator: torch.Generator | None = None
) -> TensorDict:
    """``x_1..x_T`` from ``x_0 ~ N(0, P0)``, and their noisy observations."""
    draw = torch.randn(trajectories, length + 1, 1, generator=generator)
    noise = torch.randn(trajectories, length, 1, generator=generator)
    x0 = params.initial_mean + params.initial_cov.sqrt().squeeze() * draw[:, :1]
    states = x0 + (params.transition_cov.sqrt().squeeze() * draw[:, 1:]).cumsum(1)
    observations = states + params.emission_cov.sqrt().squeeze() * noise
    return TensorDict({"state": states, "observation": observations}, batch_size=[trajectories, length])


def toy_filter(data: Any, filter_cfg: Any, num_particles: int, common: dict[str, Any]):
    """A bootstrap filter of the true model, with ``A`` learned (from its true value, 1)."""
    params = data.params["pretrain"]
    dynamics = FlowDynamics(
        1, LinearMap(1, 1, params.transition.clone()), FullGaussianNoise(params.transition_cov)
    )
    measurement = linear_gaussian_measurement(params.emission, params.emission_cov)
    return build_filter(
        dynamics=dynamics,
        measurement=measurement,
        prior=data.prior,
        num_particles=num_particles,
        resampler=common["resampler"],
    )


def kalman_errors(
    data: Any, variant: str, particles: int, noise_inflation: float, window: int
) -> torch.Tensor:
    """The exact reference: the Kalman filter of the online model (float64)."""
    online = data.params["online"]
    params = LGSSMParams(*(getattr(online, name).double() for name in online.__dataclass_fields__))
    means = kalman_filter(params, data.stream.get("observation").double()).means
    return (means - data.stream.get("state").double()).norm(dim=-1).float()


def _toy_elbo(pf: Any, ensemble_size: int | None, options: Any) -> OnlineELBOLoss:
    return OnlineELBOLoss(pf, ensemble_size=ensemble_size, **dict(options))


@pytest.fixture(scope="module")
def registered() -> Iterator[None]:
    """Register the toy task, its experiment schema and the toy method; unregister them after
    (so the doctests that list the built-in names are unaffected)."""
    from oldpf_td import methods

    ConfigStore.instance().store(group="experiment", name=TOY, node=ToyExperimentConfig)
    register_task(
        Task(
            TOY,
            params=toy_params,
            simulate=simulate_walk,
            prior=lambda states: GaussianPrior(torch.zeros(1), torch.ones(1, 1)),
            filter_builder=toy_filter,
            reference=kalman_errors,
            exact_reference="reference_kalman",
            inversion=lambda data: data.stream.get("observation"),
        )
    )
    register_method(Method(TOY_METHOD, _toy_elbo, takes_options=True))
    try:
        yield
    finally:
        TASKS.pop(TOY)
        methods._REGISTRY.pop(TOY_METHOD)


def _compose(overrides: list[str]):
    with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"):
        return compose("online_lgssm", overrides=overrides)


#: The toy task's model written out (q = 0.5, r = 1), in float64 for the Kalman filter.
TRUE = LGSSMParams(
    *(torch.tensor(v, dtype=torch.float64) for v in ([[1.0]], [[0.25]], [[1.0]], [[1.0]], [0.0], [[1.0]]))
)

TOY_RUN = [
    f"experiment={TOY}",
    f"steps={STEPS}",
    "pretrain.trajectories=20",
    "pretrain.length=10",
    f"num_particles={PARTICLES}",
    "online.window_length=10",
    "runtime.progress=false",
    "logger=none",
    f"methods=[pretrained,ol_dpf,{TOY_METHOD}]",
]


def test_a_task_registered_outside_the_package_runs_from_a_config(registered) -> None:
    assert TOY in task_names() and get_task(TOY).obs_norm is False
    cfg = _compose(TOY_RUN)
    assert cfg.experiment.name == TOY and cfg.optimizer.lr == 1e-4
    results = run_experiment(cfg)
    data = experiment_data(cfg, [cfg.seed])  # the same stream, simulated again
    assert data.task is get_task(TOY) and data.stream.batch_size == torch.Size([1, STEPS])

    # the exact reference row is the task's Kalman filter: the same numbers as one run here
    baselines = run_baseline_errors(cfg, [cfg.seed])
    assert sorted(baselines) == [
        "constant_prior_mean",
        "constant_stream_mean*",
        "observation_inversion",
        "reference_kalman",
    ]
    state, observation = data.stream.get("state"), data.stream.get("observation")
    means = kalman_filter(TRUE, observation.double()).means
    kalman = (means - state.double()).abs().squeeze(-1).float()
    torch.testing.assert_close(baselines["reference_kalman"], kalman, rtol=0, atol=0)
    torch.testing.assert_close(baselines["observation_inversion"], (observation - state).abs().squeeze(-1))

    # the frozen bootstrap filter of the (nearly) true model: within Monte Carlo error of the
    # Kalman filter's pooled error, never clearly below it (the Kalman mean is optimal)
    ratio = results["pretrained"]["rmse"] / kalman.mean().item()
    assert 0.99 < ratio < 1.04, ratio
    assert results["pretrained"]["rmse"] < 0.8 * baselines["observation_inversion"].mean().item()

    # the toy method minimises ol_dpf's loss: the same numbers, and not the frozen filter's
    toy, ol_dpf = results[TOY_METHOD], results["ol_dpf"]
    torch.testing.assert_close(toy["errors"], ol_dpf["errors"], rtol=0, atol=0)
    assert toy["log_evidence"] == ol_dpf["log_evidence"]
    assert not torch.equal(toy["errors"], results["pretrained"]["errors"])


def test_a_task_without_obs_norm_refuses_it_by_its_flag(registered) -> None:
    with pytest.raises(ValueError, match=f"study.obs_norm supports the lgssm experiment only, not '{TOY}'"):
        check_obs_norm_supported(TOY)
    with pytest.raises(ValueError, match=f"task '{TOY}' is already registered"):
        register_task(get_task(TOY))


def test_an_exact_reference_needs_a_reference() -> None:
    with pytest.raises(ValueError, match="exact_reference names a reference"):
        Task("broken", toy_params, simulate_walk, GaussianPrior, toy_filter, exact_reference="reference_x")
