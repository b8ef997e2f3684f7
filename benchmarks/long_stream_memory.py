"""Memory of online learning over a long stream (figures, not a timed test).

Run from the repository root::

    .venv/bin/python benchmarks/long_stream_memory.py [--steps 100000] [--threads 1]
        [--mode chunked|single|filter] [--chunk 1000] [--tracemalloc] [--checkpoint-every K]

It pre-trains a small NF-DPF briefly on the LGSSM (d = 2, ``code`` variant, N = 100, hidden
32, two coupling blocks, ``experiments.make_filter``) and runs ``OnlineLearner`` (method
``ol_dpf``, L = 10, one Adam step per window) over ``--steps`` online steps of the online
LGSSM, then prints, at 1k, 10k and 100k steps (those within ``--steps``) and at the end, the
process's resident set size (``/proc/self/statm``, after a ``gc.collect()``), its peak
(``getrusage``), with ``--tracemalloc`` the Python heap (current and peak; it slows the run
down, and the source lines whose live allocations grew most), and what the run keeps that
grows with the stream.

Two ways to run the stream:

- ``chunked`` (default): ``run`` is called on successive slices of ``--chunk`` steps (a
  multiple of L), carrying the particles, the model and the optimiser from slice to slice;
  each slice is simulated when it is needed (continuing the true state) and its
  ``OnlineResult`` is reduced to running sums and dropped. Nothing grows with the stream.
- ``single``: one ``run`` call over the whole stream, simulated up front (the same stream as
  the chunked mode's, so the two print the same ESS and, up to summation order, the same
  RMSE); memory is sampled from a logger at the window boundaries. What grows, by design:
  the stream itself, the per-step error tensor ``(B, T)`` (allocated at the start of
  ``run``) and the per-window metrics list (one dict of 7 floats per window). With
  ``--checkpoint-every K`` a checkpoint is written every K windows and its size is reported:
  it holds the whole error tensor and metrics list, so each write grows with the stream too.
- ``filter``: one ``ParticleFilter`` call over the whole stream (the same stream) under
  ``torch.no_grad``, with the pre-trained filter and no learning; memory is sampled from a
  forward hook on the filter step. The per-step outputs are written into tensors made at
  the first step, so only the ``(B, T, ...)`` outputs and the stream grow with it.
"""

from __future__ import annotations

import argparse
import gc
import math
import os
import resource
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path
from types import SimpleNamespace

import torch
from omegaconf import OmegaConf
from tensordict import TensorDict

from oldpf_td.data.lgssm import lgssm_params
from oldpf_td.experiments.filters_from_config import make_filter
from oldpf_td.experiments.registry import make_data
from oldpf_td.modules.linear_gaussian import LGSSMParams
from oldpf_td.offline import pretrain
from oldpf_td.online import OnlineLearner, Recording, step_errors
from oldpf_td.optim import make_optimizer

MIB = 2**20
FILTER_CONFIG = Path(__file__).resolve().parents[1] / "configs" / "filter" / "nf.yaml"
REPORT_AT = (1_000, 10_000, 100_000)


def rss_bytes() -> int:
    """The current resident set size (Linux ``/proc/self/statm``; else the peak)."""
    try:
        with open("/proc/self/statm") as handle:
            return int(handle.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return peak_rss_bytes()


def peak_rss_bytes() -> int:
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak if sys.platform == "darwin" else peak * 1024  # bytes on macOS, KiB on Linux


class StreamSimulator:
    """The online LGSSM, simulated slice by slice: each slice continues the previous state."""

    def __init__(self, params: LGSSMParams, seed: int) -> None:
        self.params = params
        self.generator = torch.Generator().manual_seed(seed)
        self.chol_q = torch.linalg.cholesky(params.transition_cov)
        self.chol_r = torch.linalg.cholesky(params.emission_cov)
        noise = torch.randn(1, params.state_dim, generator=self.generator)
        self.state = params.initial_mean + noise @ torch.linalg.cholesky(params.initial_cov).T

    def next(self, steps: int) -> TensorDict:
        p = self.params
        process = torch.randn(1, steps, p.state_dim, generator=self.generator) @ self.chol_q.T
        noise = torch.randn(1, steps, p.obs_dim, generator=self.generator) @ self.chol_r.T
        states = []
        x = self.state
        for t in range(steps):
            x = x @ p.transition.T + process[:, t]
            states.append(x)
        self.state = x
        state = torch.stack(states, 1)
        observation = state @ p.emission.T + noise
        return TensorDict({"state": state, "observation": observation}, batch_size=[1, steps])


def build_learner(args) -> OnlineLearner:
    torch.manual_seed(args.seed)
    experiment = SimpleNamespace(name="lgssm", d=2, variant="code")
    data = make_data(experiment, args.seed, args.window, 20, 20)  # pre-training set and normalisers
    cfg = OmegaConf.load(FILTER_CONFIG)  # hidden 32, two coupling blocks, systematic resampling
    pf = make_filter(data, cfg, args.particles)
    optimizer = make_optimizer(pf.parameters(), "adam", lr=0.005)
    pretrain(pf, data.pretrain, optimizer, epochs=args.pretrain_epochs, batch_size=10)
    checkpoint = None
    if args.checkpoint_every:
        checkpoint = Path(tempfile.mkdtemp(prefix="long_stream_memory_")) / "run.pt"
    return OnlineLearner(
        pf,
        "ol_dpf",
        optimizer,
        window_length=args.window,
        records=Recording(checkpoint_path=checkpoint, checkpoint_every=args.checkpoint_every or 50),
    )


class Reporter:
    def __init__(self, args, started: float) -> None:
        self.args, self.started = args, started
        marks = [s for s in REPORT_AT if s <= args.steps]
        self.marks = sorted({*marks, args.steps})
        self.rows: list[str] = []
        self.first_snapshot: tracemalloc.Snapshot | None = None
        header = "| steps | windows | wall s | RSS MiB | peak RSS MiB |"
        rule = "| ---: | ---: | ---: | ---: | ---: |"
        if args.tracemalloc:
            header += " py heap MiB | py heap peak MiB |"
            rule += " ---: | ---: |"
        header += " kept by the run |"
        rule += " --- |"
        self.rows += [header, rule]

    def heap_growth(self, top: int = 5) -> None:
        """The source lines whose live Python allocations grew most since the first report."""
        if self.first_snapshot is None:
            return
        gc.collect()
        ignore = [tracemalloc.Filter(False, tracemalloc.__file__)]
        later = tracemalloc.take_snapshot().filter_traces(ignore)
        stats = later.compare_to(self.first_snapshot.filter_traces(ignore), "lineno")
        print(f"Python heap growth since the first report, top {top} lines:")
        for stat in stats[:top]:
            frame = stat.traceback[0]
            where = f"{frame.filename}:{frame.lineno}"
            print(f"  {stat.size_diff / 1024:+9.1f} KiB {stat.count_diff:+7d} blocks  {where}")

    def due(self, steps: int) -> bool:
        return bool(self.marks) and steps >= self.marks[0]

    def record(self, steps: int, kept: str) -> None:
        while self.marks and steps >= self.marks[0]:
            self.marks.pop(0)
        gc.collect()  # count live objects, not cyclic garbage awaiting the next collection
        row = (
            f"| {steps} | {steps // self.args.window} | {time.perf_counter() - self.started:.1f} "
            f"| {rss_bytes() / MIB:.1f} | {peak_rss_bytes() / MIB:.1f} |"
        )
        if self.args.tracemalloc:
            current, peak = tracemalloc.get_traced_memory()
            row += f" {current / MIB:.2f} | {peak / MIB:.2f} |"
            if self.first_snapshot is None:
                self.first_snapshot = tracemalloc.take_snapshot()
        row += f" {kept} |"
        self.rows.append(row)
        print(row, flush=True)


def run_chunked(args, learner: OnlineLearner, simulator: StreamSimulator, reporter: Reporter) -> dict:
    particles = None
    done = 0
    squared, count, ess, windows = 0.0, 0, 0.0, 0
    while done < args.steps:
        steps = min(args.chunk, args.steps - done)
        result = learner.run(simulator.next(steps), particles=particles)
        particles = result.particles
        squared += result.errors.square().sum().item()
        count += result.errors.numel()
        ess += sum(m["ess"] for m in result.metrics)
        windows += len(result.metrics)
        done += steps
        del result
        if reporter.due(done):
            reporter.record(done, "particles (1 x N) and running sums")
    reporter.heap_growth()
    return {"rmse": math.sqrt(squared / count), "ess": ess / windows, "windows": windows}


class MemoryLogger:
    """A stand-in torchrl logger that samples memory at the report points (single mode)."""

    def __init__(self, args, reporter: Reporter, learner: OnlineLearner) -> None:
        self.args, self.reporter, self.learner = args, reporter, learner
        self.metrics_list: list | None = None

    def log_scalar(self, name: str, value: float, step: int | None = None) -> None:
        if not name.endswith("/wall_time") or step is None:
            return
        steps = (step + 1) * self.args.window
        if self.reporter.due(steps):
            kept = f"errors ({self.args.steps} floats), metrics list ({step} dicts)"
            path = self.learner.checkpoint_path
            if path is not None and path.exists():
                kept += f", checkpoint {path.stat().st_size / MIB:.2f} MiB"
            self.reporter.record(steps, kept)


def whole_stream(args, simulator: StreamSimulator) -> TensorDict:
    """The same slices as the chunked mode's, so every mode filters the same stream."""
    sizes = [min(args.chunk, args.steps - start) for start in range(0, args.steps, args.chunk)]
    return torch.cat([simulator.next(size) for size in sizes], 1)


def run_single(args, learner: OnlineLearner, simulator: StreamSimulator, reporter: Reporter) -> dict:
    learner.logger = MemoryLogger(args, reporter, learner)
    stream = whole_stream(args, simulator)
    result = learner.run(stream)
    rmse = result.errors.square().mean().sqrt().item()
    ess = sum(m["ess"] for m in result.metrics) / len(result.metrics)
    metrics_bytes = sys.getsizeof(result.metrics) + sum(
        sys.getsizeof(m) + sum(sys.getsizeof(v) for v in m.values()) for m in result.metrics
    )
    print(
        f"kept at the end: stream {stream.bytes() / MIB:.2f} MiB, errors "
        f"{result.errors.numel() * result.errors.element_size() / MIB:.2f} MiB, metrics list "
        f"{len(result.metrics)} dicts, {metrics_bytes / MIB:.2f} MiB (sys.getsizeof, keys shared)"
    )
    reporter.heap_growth()  # while the result is alive
    return {"rmse": rmse, "ess": ess, "windows": len(result.metrics)}


def run_filter(args, learner: OnlineLearner, simulator: StreamSimulator, reporter: Reporter) -> dict:
    """One ``ParticleFilter`` call over the whole stream, without a gradient."""
    stream = whole_stream(args, simulator)
    kept = f"stream {stream.bytes() / MIB:.2f} MiB and its (B, T, ...) outputs"
    steps = [0]

    def sample(module, inputs, output) -> None:
        steps[0] += 1
        if reporter.due(steps[0]):
            reporter.record(steps[0], kept)

    handle = learner.particle_filter.step.register_forward_hook(sample)
    with torch.no_grad():
        outputs, _ = learner.particle_filter.filter(stream)
    handle.remove()
    errors = step_errors(outputs["estimate"], stream["state"])
    print(f"outputs {outputs.bytes() / MIB:.2f} MiB")
    reporter.heap_growth()
    return {"rmse": errors.square().mean().sqrt().item(), "ess": outputs["ess"].mean().item(), "windows": 1}


RUNNERS = {"chunked": run_chunked, "single": run_single, "filter": run_filter}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=100_000)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--mode", choices=list(RUNNERS), default="chunked")
    parser.add_argument("--chunk", type=int, default=1000, help="steps per run call (chunked mode)")
    parser.add_argument("--particles", type=int, default=100)
    parser.add_argument("--window", type=int, default=10)
    parser.add_argument("--pretrain-epochs", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--tracemalloc", action="store_true", help="trace the Python heap (slower)")
    parser.add_argument(
        "--checkpoint-every", type=int, default=0, help="windows between checkpoints (single mode; 0: none)"
    )
    args = parser.parse_args()
    if args.steps < args.window or args.chunk % args.window:
        parser.error("--steps must be >= --window and --chunk a multiple of --window")
    if args.checkpoint_every and args.mode != "single":
        parser.error("--checkpoint-every is for --mode single")
    torch.set_num_threads(args.threads)
    if args.tracemalloc:
        tracemalloc.start()
    learner = build_learner(args)
    simulator = StreamSimulator(lgssm_params(2, "online", "code"), args.seed + 1)
    print(
        f"mode {args.mode}, {args.steps} steps, N = {args.particles}, L = {args.window}, "
        f"{args.threads} thread(s), torch {torch.__version__}; RSS after set-up "
        f"{rss_bytes() / MIB:.1f} MiB",
        flush=True,
    )
    started = time.perf_counter()
    reporter = Reporter(args, started)
    print("\n".join(reporter.rows), flush=True)
    runner = RUNNERS[args.mode]
    summary = runner(args, learner, simulator, reporter)
    wall = time.perf_counter() - started
    pace = f"{1e3 * wall / summary['windows']:.1f} ms a window"
    if args.mode == "filter":
        pace = f"one call, {1e3 * wall / args.steps:.2f} ms a step"
    print(
        f"done: {summary['windows']} windows in {wall:.1f} s ({pace}); RMSE {summary['rmse']:.6f}, "
        f"mean ESS {summary['ess']:.4f}"
    )


if __name__ == "__main__":
    main()
