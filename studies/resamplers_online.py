"""The resamplers side by side on the linear Gaussian model: memory, and online learning of ``A``.

Run from the repository root (about 15 minutes on one thread)::

    OMP_NUM_THREADS=1 .venv/bin/python studies/resamplers_online.py [--seeds 10] [--steps 1000]
    OMP_NUM_THREADS=1 .venv/bin/python studies/resamplers_online.py --only memory

The model, the particle filter and the resamplers are those of ``studies/resamplers.py`` (d = 2,
``A = [[0.9, 0.05], [0.05, 0.9]]``, ``Q = 0.1 I``, ``C = R = I``; the bootstrap filter,
resampling every step, float64; multinomial, systematic, soft, ``ot`` at ``epsilon = 0.3`` and
``1``). Two tables:

**Memory**: the bytes that autograd saves for the backward pass per filter step and stream:
every tensor packed by ``torch.autograd.graph.saved_tensors_hooks`` during the forward pass of
a window, counted once per distinct storage (a parameter saved by every step counts once), held
until the count is done; divided by the window's steps and streams. ``ot`` also with
``ot_gradient="implicit"``. N = 100 (8 streams, 10 steps) and N = 1,000 (1 stream, 2 steps);
simulation seed 0, filter seed 1000.

**Online learning**: seed ``k`` (0 to ``--seeds - 1``) simulates one stream of ``--steps`` steps
(``torch.Generator().manual_seed(k)``); all the seeds run as the members of one ensemble. Each
member learns ``A`` from ``0.5 A`` (the noises, ``C`` and the prior fixed at the truth) with
``OnlineLearner``'s ``ol_dpf`` (the online ELBO, windows of 10 steps, particles carried, the
``values`` gradient: for ``ot`` through the Sinkhorn iterations), Adam at ``--lr``, N = 100,
filter seed 1. Per resampler, over the seeds: the final ``||A_T - A|| / ||A||`` (Frobenius),
the RMSE (per coordinate) to the true state over the last fifth of the stream, and the time per
step (forward and backward, all the members at once). Beside them, on the same streams: the
frozen start (the filter with ``0.5 A``, systematic, nothing learned), the Kalman filter with the
true model and with the start, the inverted observation (``C^+ y = y``) and the constant 0 (the
prior mean).
"""

from __future__ import annotations

import argparse
import dataclasses
import time
import warnings
from collections.abc import Callable

import torch
from resamplers import EVERY_STEP, F64, RESAMPLERS, model, summary
from tensordict import TensorDict

from oldpf_td.data.kalman import kalman_filter
from oldpf_td.data.lgssm import simulate_lgssm
from oldpf_td.modules.filter import build_filter
from oldpf_td.modules.learned_linear_gaussian import learned_linear_gaussian, linear_gaussian_values
from oldpf_td.modules.linear_gaussian import known_linear_gaussian
from oldpf_td.modules.priors import GaussianPrior
from oldpf_td.modules.resampling import Resampler
from oldpf_td.online import LearningOptions, OnlineLearner
from oldpf_td.optim import make_optimizer

PARTICLES = 100
WINDOW = 10
START_FACTOR = 0.5
#: The last fraction of the stream over which the final RMSE is taken.
FINAL_FRACTION = 0.2
#: (particles, streams, steps) of the memory count.
MEMORY_SETTINGS = ((100, 8, 10), (1000, 1, 2))
MEMORY_RESAMPLERS: dict[str, Callable[[], Resampler]] = {
    **RESAMPLERS,
    "ot, epsilon 0.3, implicit": lambda: Resampler(
        "ot", EVERY_STEP, epsilon=0.3, max_iterations=1000, ot_gradient="implicit"
    ),
    "ot, epsilon 1, implicit": lambda: Resampler(
        "ot", EVERY_STEP, epsilon=1.0, max_iterations=1000, ot_gradient="implicit"
    ),
}


def saved_tensor_bytes(forward: Callable[[], object]) -> int:
    """The bytes of the distinct storages that autograd saves for backward while ``forward`` runs.

    Every saved tensor is held until the count is done, so no storage is freed and reused
    under another tensor's count.
    """
    storages: dict[int, int] = {}
    held: list[torch.Tensor] = []

    def pack(tensor: torch.Tensor) -> torch.Tensor:
        storage = tensor.untyped_storage()
        storages[storage.data_ptr()] = storage.nbytes()
        held.append(tensor)
        return tensor

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda tensor: tensor):
        result = forward()
    total = sum(storages.values())
    held.clear()
    del result
    return total


def memory_per_step(make: Callable[[], Resampler], particles: int, streams: int, steps: int) -> float:
    """Bytes saved for backward per filter step and stream (:func:`saved_tensor_bytes`)."""
    dynamics, measurement, prior = known_linear_gaussian(model())
    pf = build_filter(
        dynamics=dynamics, measurement=measurement, prior=prior, num_particles=particles, resampler=make()
    )
    dynamics.mean_map.layer.weight.requires_grad_(True)  # the gradient in A, as in resamplers.py
    generator = torch.Generator().manual_seed(0)
    data = simulate_lgssm(model(), batch_size=streams, num_steps=steps, generator=generator)
    window = TensorDict({"observation": data["observation"]}, [streams, steps])
    torch.manual_seed(1000)
    return saved_tensor_bytes(lambda: pf.filter(window)) / (steps * streams)


def memory_table() -> None:
    """Print the memory table (see the module)."""
    print("KiB saved for backward per filter step and stream (distinct storages)")
    header = " | ".join(f"N = {particles:,}" for particles, _, _ in MEMORY_SETTINGS)
    print(f"| resampler | {header} |")
    print("| --- |" + " --- |" * len(MEMORY_SETTINGS))
    for name, make in MEMORY_RESAMPLERS.items():
        cells = [f"{memory_per_step(make, *setting) / 1024:,.0f}" for setting in MEMORY_SETTINGS]
        print(f"| {name} | " + " | ".join(cells) + " |", flush=True)


def streams(seeds: int, steps: int) -> TensorDict:
    """``[E, T]`` observations and states: member ``k`` is seed ``k``'s stream, whatever the others."""
    rows = [
        simulate_lgssm(model(), batch_size=1, num_steps=steps, generator=torch.Generator().manual_seed(seed))
        for seed in range(seeds)
    ]
    return TensorDict(
        {key: torch.cat([row[key] for row in rows]) for key in ("observation", "state")}, [seeds, steps]
    )


def rmse(squared_errors: torch.Tensor, final_steps: int) -> list[float]:
    """Per member, the per-coordinate RMSE over the last ``final_steps`` steps of ``(E, T)``
    summed squared errors (over the state's two coordinates)."""
    return squared_errors[:, -final_steps:].mean(1).div(2).sqrt().tolist()


def start_model():
    """The learners' start: the truth with ``A`` times :data:`START_FACTOR`."""
    truth = model()
    return dataclasses.replace(truth, transition=START_FACTOR * truth.transition)


def learn(
    make: Callable[[], Resampler] | None, stream: TensorDict, lr: float
) -> dict[str, list[float] | torch.Tensor | float]:
    """``ol_dpf`` from the start with the resampler ``make`` makes (``None``: the frozen start,
    systematic, nothing learned): final relative error of ``A``, squared errors, time a step."""
    members, steps = stream.batch_size
    learns = make is not None
    dynamics, measurement = learned_linear_gaussian(
        start_model(), members, learn=("transition",) if learns else (), noise_parameterisation="bounded"
    )  # the fixed noises as the committed table had them
    truth = model()
    pf = build_filter(
        dynamics=dynamics,
        measurement=measurement,
        prior=GaussianPrior(truth.initial_mean, truth.initial_cov),
        num_particles=PARTICLES,
        resampler=make() if learns else RESAMPLERS["systematic"](),
    )
    optimizer = make_optimizer(pf.parameters(), "adam", lr=lr) if learns else None
    learner = OnlineLearner(
        pf,
        "ol_dpf" if learns else "pretrained",
        optimizer,
        window_length=WINDOW,
        options=LearningOptions(ensemble_size=members, elbo_options={"resampling_gradient": "values"}),
    )
    start = time.perf_counter()
    run = learner.run(stream, generator=torch.Generator().manual_seed(1))
    seconds = time.perf_counter() - start
    transition = linear_gaussian_values(dynamics, measurement)["transition"].to(F64)
    error = (transition - truth.transition).flatten(1).norm(dim=1) / truth.transition.norm()
    return {"a_error": error.tolist(), "squared": run.errors.square(), "step_ms": 1e3 * seconds / steps}


def kalman_squared(stream: TensorDict, params) -> torch.Tensor:
    """``(E, T)`` squared errors of the Kalman filter with ``params`` on the stream."""
    result = kalman_filter(params, stream["observation"])
    return (result.means - stream["state"]).square().sum(-1)


def learning_table(seeds: int, steps: int, lr: float) -> None:
    """Print the online-learning table (see the module)."""
    stream = streams(seeds, steps)
    final = int(FINAL_FRACTION * steps)
    print(
        f"{seeds} seeds (one stream each, the members of one ensemble) x {steps} steps, N = {PARTICLES}, "
        f"windows of {WINDOW}, Adam lr {lr}, A from {START_FACTOR} A; RMSE over the last {final} steps; "
        f"torch {torch.__version__}, {torch.get_num_threads()} thread(s); mean (standard error) over seeds"
    )
    print("| filter | final relative error of A | final RMSE to the state | ms a step (forward + backward) |")
    print("| --- | --- | --- | --- |")
    state = stream["state"]
    baselines = {
        "Kalman filter, true model": kalman_squared(stream, model()),
        f"Kalman filter, the start ({START_FACTOR} A)": kalman_squared(stream, start_model()),
        "inverted observation (y)": (stream["observation"] - state).square().sum(-1),
        "constant 0 (the prior mean)": state.square().sum(-1),
    }
    for name, squared in baselines.items():
        a_error = 0.0 if "true" in name else START_FACTOR if "start" in name else None
        a_cell = "" if a_error is None else f"{a_error:.4f}"
        print(f"| {name} | {a_cell} | {summary(rmse(squared, final), 4)} | |", flush=True)
    rows = {"frozen start (systematic, nothing learned)": None, **RESAMPLERS}
    for name, make in rows.items():
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", RuntimeWarning)
            run = learn(make, stream, lr)
        unconverged = sum("Sinkhorn did not reach" in str(w.message) for w in caught)
        label = name if make is None else f"ol_dpf, {name}"
        label += f" ({unconverged} unconverged Sinkhorn warnings)" if unconverged else ""
        cells = [summary(run["a_error"], 4), summary(rmse(run["squared"], final), 4), f"{run['step_ms']:.1f}"]
        print(f"| {label} | " + " | ".join(cells) + " |", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--lr", type=float, default=0.02)
    parser.add_argument("--only", choices=("memory", "learning"), default=None)
    args = parser.parse_args()
    torch.set_default_dtype(F64)
    if args.only != "learning":
        memory_table()
    if args.only != "memory":
        learning_table(args.seeds, args.steps, args.lr)


if __name__ == "__main__":
    main()
