"""The resamplers side by side on the main job's tracking streams.

Run from the repository root (a shortened protocol: 2,000 of the main job's 5,000 steps; all the
rows take about an hour on one thread, ``--resamplers`` and ``--filters`` pick some by name)::

    OMP_NUM_THREADS=1 .venv/bin/python studies/resamplers_tracking.py [--seeds 0 1 ... 9] [--steps 2000]
    OMP_NUM_THREADS=1 .venv/bin/python studies/resamplers_tracking.py --spread 40   # about a minute

The main job's streams (``configs/online_tracking.yaml``, one seed at a time as the main job
runs by default: seed ``k`` simulates its pre-training set and its online stream, the turn
constant ``a = +5`` in pre-training and ``-5`` online; the filters start from the box of its
pre-training states), filtered by bootstrap filters of the tracking models (``N = 100``, the
process noise inflated 100 times, resampling every step, float32) with each resampler:
multinomial, systematic, soft (systematic, ``alpha = 0.5``) and ``ot`` at ``epsilon = 0.3`` and
``1`` with the default ``std`` scaling (those of ``studies/resamplers.py``), and with
``diameter`` scaling at ``epsilon = 0.3`` and ``0.03`` and with ``per_coordinate`` scaling at
``0.3`` and ``1`` (tolerance 1e-3, at most 1,000 iterations). Per resampler, three filters:

- **the true model**: the online ``a = -5``, nothing learned (the main job's reference filter);
- **the frozen start**: the pre-training ``a = +5``, nothing learned;
- **learned online**: the known kinematic form with the turn constant ``a`` learned from ``+5``
  (``filter.dynamics=known``), by ``OnlineLearner``'s ``ol_dpf`` (the online ELBO, windows of
  10 steps, the ``values`` gradient: for ``ot`` through the Sinkhorn iterations, which see how
  the weights move the cloud), Adam at ``--lr`` (the report's research switch, ``online.lr=0.05``).

The figures per filter, over the seeds that it finishes: the mean over steps of the per-step
error ``||x_hat_t - x_t||`` (all five coordinates, as the main job reports it), over the whole
stream and over its last fifth, the median over the seeds and the mean (standard error); for
the learner the final ``a`` (median and range); the time per step of one stream (without
autograd when nothing learns, forward and backward when it learns); the bytes autograd saves for
backward per step in the learner's first window (:func:`resamplers_online.saved_tensor_bytes`);
the seeds on which the filter raised, with the step of the window where it did. Beside them the
inverted observation (each reading inverted alone with the true sensor) and the constant guesses.
Every filter draws from ``torch.Generator().manual_seed(1)``.

``--spread EVERY`` measures instead how much one OT resampling contracts the cloud: the weighted
clouds of the true-model filter with systematic resampling, every ``EVERY`` steps of each seed,
each transported with the options of :data:`SPREAD_OPTIONS`; per coordinate (and for the
covariance's trace) the median over the clouds of the variance after over the weighted variance
before; and the clouds' squared diameter over their weighted covariance's trace, and their ESS.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir
from resamplers import EVERY_STEP, RESAMPLERS, summary
from resamplers_online import saved_tensor_bytes

import oldpf_td.experiments.config_schema  # noqa: F401  (registers the configs' schema)
from oldpf_td.data.windows import RollingWindows
from oldpf_td.experiments.baselines import INVERSION, constant_errors, inversion_errors
from oldpf_td.experiments.registry import ExperimentData, experiment_data
from oldpf_td.experiments.tasks.tracking.models import TrackingDynamics, TrackingMeasurement
from oldpf_td.modules.filter import ParticleFilter, build_filter, drawing_from
from oldpf_td.modules.resampling import Resampler
from oldpf_td.modules.transport import OTOptions, transport_cloud
from oldpf_td.online import LearningOptions, OnlineLearner
from oldpf_td.optim import make_optimizer

CONFIGS = str(Path(__file__).resolve().parents[1] / "configs")
PARTICLES = 100
NOISE_INFLATION = 100.0
WINDOW = 10
FINAL_FRACTION = 0.2
#: The filters per resampler: (label, the stage whose model the filter believes, learns the turn).
FILTERS = (
    ("true model (a = -5)", "online", False),
    ("frozen start (a = +5)", "pretrain", False),
    ("ol_dpf, a learned from +5", "pretrain", True),
)


def _scaled_ot(epsilon: float, scaling: str) -> Callable[[], Resampler]:
    return lambda: Resampler("ot", EVERY_STEP, epsilon=epsilon, max_iterations=1000, scaling=scaling)


TRACKING_RESAMPLERS: dict[str, Callable[[], Resampler]] = {
    **RESAMPLERS,
    "ot, epsilon 0.3, diameter scaling": _scaled_ot(0.3, "diameter"),
    "ot, epsilon 0.03, diameter scaling": _scaled_ot(0.03, "diameter"),
    "ot, epsilon 0.3, per_coordinate scaling": _scaled_ot(0.3, "per_coordinate"),
    "ot, epsilon 1, per_coordinate scaling": _scaled_ot(1.0, "per_coordinate"),
}
#: The OT options whose contraction ``--spread`` measures, by label.
SPREAD_OPTIONS: dict[str, OTOptions] = {
    "std, epsilon 0.3": OTOptions(0.3, max_iterations=1000, scaling="std"),
    "diameter, epsilon 0.3": OTOptions(0.3, max_iterations=1000, scaling="diameter"),
    "diameter, epsilon 0.03": OTOptions(0.03, max_iterations=1000, scaling="diameter"),
    "per_coordinate, epsilon 0.3": OTOptions(0.3, max_iterations=1000, scaling="per_coordinate"),
    "per_coordinate, epsilon 1": OTOptions(1.0, max_iterations=1000, scaling="per_coordinate"),
}
COORDINATES = ("x1", "x2", "v1", "v2", "omega")


@dataclass
class Run:
    """One filter on one seed: per-step errors ``(T,)`` (``None`` where it raised), ms a step,
    the final turn constant (a learner), the KiB saved a step, what it raised and where."""

    errors: torch.Tensor | None = None
    step_ms: float = math.nan
    turn: float | None = None
    saved_kib: float | None = None
    failure: str = ""


class WindowCounter:
    """An :class:`~oldpf_td.online.OnlineLearner` plug-in that remembers the last window done."""

    def __init__(self) -> None:
        self.done = 0

    def metrics(self, learner: OnlineLearner, window_index: int) -> dict[str, float]:
        """Record ``window_index`` as done; no metrics."""
        self.done = window_index + 1
        return {}


def tracking_filter(data: ExperimentData, stage: str, learns: bool, resampler: Resampler) -> ParticleFilter:
    """The bootstrap filter of the tracking model of ``stage``; with ``learns`` its turn
    constant is a parameter."""
    params = data.params[stage]
    return build_filter(
        dynamics=TrackingDynamics(params, NOISE_INFLATION, learn_turn=learns),
        measurement=TrackingMeasurement(params),
        prior=data.prior,
        num_particles=PARTICLES,
        resampler=resampler,
    )


def saved_kib_per_step(pf: ParticleFilter, data: ExperimentData) -> float:
    """KiB that autograd saves for backward per step in the first window (the ELBO's forward pass
    through the filter), drawing from its own seeded stream."""
    window = next(iter(RollingWindows(data.stream, WINDOW))).exclude("state")
    with drawing_from(torch.Generator().manual_seed(1)), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # unconverged Sinkhorn rows: as they are
        saved = saved_tensor_bytes(lambda: pf.filter(window))
    return saved / 1024 / window.batch_size[1]


def run_filter(
    data: ExperimentData, stage: str, learns: bool, make: Callable[[], Resampler], lr: float
) -> Run:
    """One filter over one seed's stream (see :class:`Run`)."""
    pf = tracking_filter(data, stage, learns, make())
    result = Run()
    if learns:
        try:
            result.saved_kib = saved_kib_per_step(pf, data)
        except Exception as error:  # raised in the first window: a result too
            result.failure = f"{type(error).__name__} in the first window (the memory count)"
            return result
    counter = WindowCounter()
    learner = OnlineLearner(
        pf,
        "ol_dpf" if learns else "pretrained",
        make_optimizer(pf.parameters(), "adam", lr=lr) if learns else None,
        window_length=WINDOW,
        options=LearningOptions(elbo_options={"resampling_gradient": "values"}),
        plugins=[counter],
    )
    start = time.perf_counter()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # unconverged Sinkhorn rows: run as they are
            run = learner.run(data.stream, generator=torch.Generator().manual_seed(1))
    except Exception as error:  # a filter that raises is a result: where and why
        result.failure = f"{type(error).__name__} at step {counter.done * WINDOW}"
        return result
    result.step_ms = 1e3 * (time.perf_counter() - start) / data.stream.batch_size[1]
    result.errors = run.errors[0]
    if learns:
        result.turn = pf.step.module["propose"].dynamics.a.item()
    return result


class CloudRecorder(Resampler):
    """A systematic resampler (every step) that keeps a copy of the weighted cloud it is given every
    ``every`` steps: ``clouds``, a list of ``(x, log_weight)``."""

    def __init__(self, every: int) -> None:
        super().__init__("systematic", EVERY_STEP)
        self.every, self.calls, self.clouds = every, 0, []

    def forward(self, tensordict):
        """Record the candidates every ``every`` calls, then resample them."""
        if self.calls % self.every == 0:
            cloud = tensordict.get(self.in_key)
            self.clouds.append((cloud["x"].detach().clone(), cloud["log_weight"].detach().clone()))
        self.calls += 1
        return super().forward(tensordict)


def weighted_variance(x: torch.Tensor, log_weight: torch.Tensor) -> torch.Tensor:
    """The weighted variance ``(B, d)`` of each coordinate of the cloud ``x`` ``(B, N, d)``."""
    weight = log_weight.exp().unsqueeze(-1)
    mean = (weight * x).sum(1, keepdim=True)
    return (weight * (x - mean).square()).sum(1)


def spread_table(seeds: list[ExperimentData], every: int) -> None:
    """Print the contraction of one OT resampling (see ``--spread``)."""
    clouds = []
    for data in seeds:
        recorder = CloudRecorder(every)
        learner = OnlineLearner(
            tracking_filter(data, "online", False, recorder), "pretrained", None, window_length=WINDOW
        )
        learner.run(data.stream, generator=torch.Generator().manual_seed(1))
        clouds += recorder.clouds
    print(
        f"{len(clouds)} weighted clouds (every {every}th step of the true-model filter with systematic "
        f"resampling, {len(seeds)} seeds), float32; per coordinate the median over the clouds of the "
        "variance after one OT resampling over the weighted variance before (1: the spread kept; a "
        "coordinate whose weighted variance is 0 left out), and of the covariance's trace; clouds whose "
        "result is not finite are counted apart"
    )
    print("| OT options | " + " | ".join(COORDINATES) + " | trace | not finite |")
    print("| --- |" + " --- |" * (len(COORDINATES) + 2))
    for label, options in SPREAD_OPTIONS.items():
        ratios, broken = [], 0
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # unconverged Sinkhorn rows: as they are
            for x, log_weight in clouds:
                try:
                    moved = transport_cloud({"x": x}, log_weight, options)["x"]
                except ValueError:
                    broken += 1
                    continue
                if not torch.isfinite(moved).all():
                    broken += 1
                    continue
                uniform = torch.full_like(log_weight, -math.log(log_weight.shape[-1]))
                after, before = weighted_variance(moved, uniform), weighted_variance(x, log_weight)
                ratios.append(
                    torch.cat([after, after.sum(-1, keepdim=True)], -1) / before.sum(-1, keepdim=True)
                )
                ratios[-1][..., :-1] = after / before  # nan where a weighted variance is 0 (ESS 1)
        median = (
            torch.cat(ratios).nanmedian(0).values if ratios else torch.full((len(COORDINATES) + 1,), math.nan)
        )
        print(
            f"| {label} | " + " | ".join(f"{value:.3g}" for value in median.tolist()) + f" | {broken} |",
            flush=True,
        )
    diameters, traces, sizes = [], [], []
    for x, log_weight in clouds:
        diameters.append((x.unsqueeze(2) - x.unsqueeze(1)).square().sum(-1).flatten(1).amax(1))
        traces.append(weighted_variance(x, log_weight).sum(-1))
        sizes.append(1.0 / log_weight.exp().square().sum(-1))
    ratio = (torch.cat(diameters) / torch.cat(traces)).quantile(torch.tensor([0.1, 0.5, 0.9]))
    ess = torch.cat(sizes).quantile(torch.tensor([0.1, 0.5, 0.9]))
    print(
        "\nThe clouds: the largest squared distance between two particles over the trace of the weighted "
        f"covariance, quantiles 10/50/90%: {', '.join(f'{v:.3g}' for v in ratio.tolist())}; the ESS: "
        f"{', '.join(f'{v:.3g}' for v in ess.tolist())}"
    )


def error_cells(errors: list[torch.Tensor], final: int) -> list[str]:
    """Median and mean (standard error) over seeds of the mean per-step error, whole and final."""
    cells = []
    for part in (slice(None), slice(-final, None)):
        per_seed = [seed_errors[part].mean().item() for seed_errors in errors]
        cells += [f"{statistics.median(per_seed):.1f}", summary(per_seed, 1)] if per_seed else ["", ""]
    return cells


def row_cells(runs: list[Run], seeds: list[int], final: int) -> list[str]:
    """The table cells of one filter's runs over the seeds."""
    done = [run for run in runs if run.failure == ""]
    turns = [run.turn for run in done if run.turn is not None]
    saved = [run.saved_kib for run in runs if run.saved_kib is not None]
    failures = "; ".join(f"seed {seed}: {run.failure}" for seed, run in zip(seeds, runs) if run.failure)
    return [
        str(len(done)),
        *error_cells([run.errors for run in done], final),
        f"{statistics.median(turns):.2f} ({min(turns):.2f}, {max(turns):.2f})" if turns else "",
        f"{statistics.median([run.step_ms for run in done]):.1f}" if done else "",
        f"{statistics.fmean(saved):,.0f}" if saved else "",
        failures,
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=list(range(10)))
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--lr", type=float, default=0.05)
    parser.add_argument("--resamplers", nargs="+", help="only the resamplers whose name contains one")
    parser.add_argument("--filters", nargs="+", help="only the filters whose label contains one")
    parser.add_argument("--no-baselines", action="store_true", help="leave out the baselines' rows")
    parser.add_argument(
        "--spread", type=int, metavar="EVERY", help="instead: one OT step's contraction, every EVERY steps"
    )
    args = parser.parse_args()
    with initialize_config_dir(config_dir=CONFIGS, version_base="1.3"):
        cfg = compose("online_tracking", overrides=["logger=none", f"steps={args.steps}"])
    seeds = [experiment_data(cfg, seed) for seed in args.seeds]
    if args.spread:
        spread_table(seeds, args.spread)
        return
    final = int(FINAL_FRACTION * args.steps)
    print(
        f"seeds {args.seeds[0]}-{args.seeds[-1]} ({len(args.seeds)}, one at a time) x {args.steps} steps, "
        f"N = {PARTICLES}, noise x{NOISE_INFLATION:.0f}, windows of {WINDOW}, Adam lr {args.lr}; error: the "
        f"mean per-step ||x_hat - x||, median and mean (standard error) over the seeds finished; final: the "
        f"last {final} steps; torch {torch.__version__}, {torch.get_num_threads()} thread(s)"
    )
    print(
        "| filter | resampler | seeds finished | median | mean | final median | final mean "
        "| final a (median, range) | ms a step | KiB saved a step | raised |"
    )
    print("| --- |" + " --- |" * 10)
    baselines = (
        [] if args.no_baselines else [{**inversion_errors(data), **constant_errors(data)} for data in seeds]
    )
    for name in baselines[0] if baselines else []:
        label = "the inverted observation" if name == INVERSION else name
        errors = [per_seed[name][0] for per_seed in baselines]
        cells = [str(len(errors)), *error_cells(errors, final), "", "", "", ""]
        print(f"| {label} | | " + " | ".join(cells) + " |", flush=True)
    for label, stage, learns in FILTERS:
        if args.filters and not any(part in label for part in args.filters):
            continue
        for name, make in TRACKING_RESAMPLERS.items():
            if args.resamplers and not any(part in name for part in args.resamplers):
                continue
            runs = [run_filter(data, stage, learns, make, args.lr) for data in seeds]
            print(
                f"| {label} | {name} | " + " | ".join(row_cells(runs, args.seeds, final)) + " |", flush=True
            )


if __name__ == "__main__":
    main()
