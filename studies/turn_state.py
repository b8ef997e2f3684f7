"""Would dynamics that carry the turn rate follow the shift, without learning anything?

The main job's streams (seeds 0-9, the a = +5 -> -5 shift), filtered with no network and no
learning: the coordinated-turn kinematics (the position moves along the velocity, the velocity
turns at the state's own turn rate, the turn rate is carried), a fixed diagonal Gaussian noise,
the sensor's true constants, N = 100, a bootstrap proposal. The turn rate is part of the state,
so nothing about the turn constant needs learning: whatever turn the target makes, the particles
can carry it. Each row changes one thing: the start (the true initial state, or the main job's
box of pre-training states), the main job's defensive share (10% of the particles from the
inverted observation, a 1% jump to the broad birth density), the noise, the main proposal (the
dynamics, or the linearised locally optimal proposal: one extended-Kalman update a particle),
the number of particles (100, the main job's, or 1,000). Beside them, the
inverted observation, the true-model filter (N = 100, noise inflated 100 times) and the constant
guesses.

For each row: the pooled RMSE per seed (the mean per-step error), the mean ESS, and the first
step at which the error over the last 100 steps exceeds 200 (the filter lost the target;
"-" where it never does).

    python studies/turn_state.py                 # seeds 0-9, 5,000 steps
    python studies/turn_state.py --seeds 0 1 2 --steps 2000
    python studies/turn_state.py --near-sensor   # the ESS where the target passes its sensor
"""

from __future__ import annotations

import argparse
import statistics
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir
from torch import nn

import oldpf_td.experiments.config_schema  # noqa: F401  (registers the configs' schema)
from oldpf_td.data.windows import RollingWindows
from oldpf_td.experiments.baselines import (
    INVERSION,
    constant_errors,
    inversion_errors,
    optimal_reference_errors,
)
from oldpf_td.experiments.registry import experiment_data
from oldpf_td.experiments.tasks.tracking.models import (
    KinematicMean,
    SensorInversionProposal,
    TrackingMeasurement,
    tracking_birth,
)
from oldpf_td.experiments.tasks.tracking.simulator import initial_state
from oldpf_td.modules.defensive import defend
from oldpf_td.modules.dynamics import FlowDynamics
from oldpf_td.modules.filter import build_filter
from oldpf_td.modules.linearised import LinearisedGaussianProposal
from oldpf_td.modules.noise import DiagonalGaussianNoise
from oldpf_td.modules.priors import GaussianPrior
from oldpf_td.online import step_errors

CONFIGS = str(Path(__file__).resolve().parents[1] / "configs")
#: The noise of the kinematic model (position m, velocity m/s, turn rate rad/s), per step.
SHARP = (3.0, 1.0, 3e-4)
WIDE = (12.0, 5.0, 3e-3)
#: (label, start, defensive share, noise, main proposal, particles)
ROWS = [
    ("true start, no defensive share", "true", False, SHARP, "bootstrap", 100),
    ("true start, no defensive share, wider noise", "true", False, WIDE, "bootstrap", 100),
    ("true start, the defensive share", "true", True, SHARP, "bootstrap", 100),
    ("true start, the defensive share, wider noise", "true", True, WIDE, "bootstrap", 100),
    ("the box start, no defensive share", "box", False, SHARP, "bootstrap", 100),
    ("the box start, the defensive share (the main job's)", "box", True, SHARP, "bootstrap", 100),
    ("true start, no defensive share, linearised proposal", "true", False, SHARP, "linearised", 100),
    ("the box start, the defensive share, linearised proposal", "box", True, SHARP, "linearised", 100),
    ("the box start, the defensive share, N = 1,000", "box", True, SHARP, "bootstrap", 1000),
    ("the box start, the share, linearised proposal, N = 1,000", "box", True, SHARP, "linearised", 1000),
]
LOST = 200.0
#: Within this distance of its sensor (m) the target's range reading is sharper than the transition.
NEAR = 100.0


def _noise(scales: tuple[float, float, float]) -> DiagonalGaussianNoise:
    position, velocity, turn = scales
    scale = torch.tensor([position, position, velocity, velocity, turn])
    return DiagonalGaussianNoise(5, scale, learnable=False, parameterisation="bounded")


def _filter(data, row: tuple, cfg):
    _, start, defensive, scales, main_proposal, particles = row
    params = data.params["pretrain"]  # the sensor is the same in both stages; only the turn differs
    dynamics = FlowDynamics(5, KinematicMean(nn.Identity(), params.sampling_period), _noise(scales), None)
    measurement = TrackingMeasurement(params)
    proposal = LinearisedGaussianProposal(dynamics, measurement) if main_proposal == "linearised" else None
    if defensive:
        dynamics, proposal = defend(
            dynamics,
            proposal,
            SensorInversionProposal(measurement),
            tracking_birth(params),
            cfg.filter.defensive_fraction,
            cfg.filter.jump,
        )
    prior = data.prior
    if start == "true":
        x0 = initial_state(data.params["online"], 1)[0]
        prior = GaussianPrior(x0, torch.diag(torch.tensor([10.0, 10.0, 1.0, 1.0, 1e-3]) ** 2))
    return build_filter(
        dynamics=dynamics,
        proposal=proposal,
        measurement=measurement,
        prior=prior,
        num_particles=particles,
        ess_threshold=1.0,
    )


def _run(pf, stream, window: int) -> tuple[torch.Tensor, torch.Tensor]:
    torch.manual_seed(1)
    errors, ess, state = [], [], None
    with torch.no_grad():
        for chunk in RollingWindows(stream, window):
            outputs, state = pf.filter(chunk, state)
            errors.append(step_errors(outputs.get("estimate"), chunk.get("state")))
            ess.append(outputs.get("ess"))
    return torch.cat(errors, 1), torch.cat(ess, 1)


def _first_loss(errors: torch.Tensor) -> str:
    rolling = errors.unfold(0, 100, 1).mean(-1)
    lost = (rolling > LOST).nonzero()
    return "-" if lost.numel() == 0 else str(int(lost[0, 0]) + 100)


def _line(label: str, errors: torch.Tensor, ess: torch.Tensor | None = None) -> str:
    pooled = errors.mean(1).tolist()
    cells = [f"{statistics.median(pooled):.1f}", f"{min(pooled):.1f}", f"{max(pooled):.1f}"]
    cells.append(" / ".join(f"{v:.0f}" for v in pooled))
    cells.append("" if ess is None else f"{ess.mean().item():.0f}")
    cells.append("" if ess is None else " / ".join(_first_loss(e) for e in errors))
    return f"| {label} | " + " | ".join(cells) + " |"


def _near_sensor(data, cfg) -> None:
    """The median ESS at the steps where the target is within ``NEAR`` m of its sensor, and at the
    others, for the rows from the true start without a share (bootstrap and linearised)."""
    states = data.stream.get("state")
    near = (states[..., :2] - torch.tensor(data.params["online"].sensor)).norm(dim=-1) < NEAR
    print(f"steps within {NEAR:.0f} m of the sensor: {near.float().mean().item():.1%}")
    print("| row | median ESS near the sensor | elsewhere | median RMSE |")
    print("| --- | --- | --- | --- |")
    for row in (r for r in ROWS if r[1] == "true" and not r[2] and r[3] == SHARP):
        errors, ess = _run(_filter(data, row, cfg), data.stream, cfg.online.window_length)
        cells = [ess[near].median(), ess[~near].median(), errors.mean(1).median()]
        print(f"| {row[0]} | " + " | ".join(f"{c.item():.1f}" for c in cells) + " |", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--seeds", type=int, nargs="+", default=list(range(10)))
    parser.add_argument("--steps", type=int, default=5000)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument(
        "--near-sensor", action="store_true", help="only the ESS where the target passes its sensor"
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    with initialize_config_dir(config_dir=CONFIGS, version_base="1.3"):
        cfg = compose("online_tracking", overrides=["logger=none", f"steps={args.steps}"])
    data = experiment_data(cfg, args.seeds)
    if args.near_sensor:
        _near_sensor(data, cfg)
        return
    print("| row | median | min | max | per seed | mean ESS | lost at step |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    print(_line("the inverted observation", inversion_errors(data)[INVERSION]))
    variant, window = cfg.experiment.variant, cfg.online.window_length
    torch.manual_seed(1)  # the reference filter draws from the global generator
    reference = optimal_reference_errors(data, variant, cfg.num_particles, 100.0, window)
    print(_line("the true model, N = 100, noise x100", reference))
    reference = optimal_reference_errors(data, variant, 1000, 100.0, window)
    print(_line("the true model, N = 1,000, noise x100", reference))
    for name, errors in constant_errors(data).items():
        print(_line(f"constant: {name}", errors), flush=True)
    for row in ROWS:
        pf = _filter(data, row, cfg)
        errors, ess = _run(pf, data.stream, cfg.online.window_length)
        print(_line(f"{row[0]}, noise {row[3]}", errors, ess), flush=True)


if __name__ == "__main__":
    main()
