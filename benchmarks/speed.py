"""Many streams in one vectorised pass against a plain loop over stand-alone filters.

Run from the repository root::

    .venv/bin/python benchmarks/speed.py [--threads 1] [--streams 1 50 500] [--particles 100 1000]
    .venv/bin/python benchmarks/speed.py --device cuda --streams 1 50 500 5000 --particles 100 1000 10000

For every ``N`` (particles) and ``B`` (independent streams, each its own NF-DPF with its own
parameters and optimiser state: ``ensemble_size=B``) it prints

- the time of one filter step (no gradient), per step of a ``--window``-step window;
- the time of one online-learning window: ``OnlineELBOLoss`` forward and backward over the
  window and one AdamW step;
- the same two figures for a plain Python loop over ``B`` stand-alone filters, measured in the
  same process (the loop times ``min(B, --loop-members)`` of them and scales the sum to ``B``:
  the members are independent calls, so the loop's cost is linear in ``B``), and the ratio;
- the peak memory of that configuration: resident set size (CPU) of a fresh subprocess, or
  ``torch.cuda.max_memory_allocated`` (CUDA).

A configuration whose memory above the import floor, extrapolated linearly in ``B`` from the
previous one at the same ``N``, would exceed ``--max-gib`` is skipped and says so. Each figure is the best of
``--repeats`` medians (see ``step_speed.best_median``) after a warm-up.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import torch
from tensordict import TensorDict

sys.path.insert(0, str(Path(__file__).resolve().parent))
from step_speed import best_median, build

from oldpf_td.modules.filter import ParticleFilter
from oldpf_td.objectives import OnlineELBOLoss
from oldpf_td.optim import make_optimizer


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _window(batch: int, length: int, dim: int, device: torch.device) -> TensorDict:
    observation = torch.randn(batch, length, dim, device=device)
    return TensorDict({"observation": observation}, batch_size=[batch, length], device=device)


def filter_fn(pf: ParticleFilter, window: TensorDict, device: torch.device) -> Callable[[], object]:
    """Filter the window (no gradient) from fixed particles."""
    particles = pf.init_particles(window.batch_size[0])

    def run() -> object:
        with torch.no_grad():
            out = pf.filter(window, particles)
        _sync(device)
        return out

    return run


def learn_fn(
    pf: ParticleFilter, window: TensorDict, members: int | None, device: torch.device
) -> Callable[[], object]:
    """One online-learning window: ELBO forward and backward, one AdamW step."""
    loss = OnlineELBOLoss(pf, ensemble_size=members)
    optimizer = make_optimizer(pf.parameters(), "adamw", lr=1e-4)
    particles = pf.init_particles(window.batch_size[0])

    def run() -> object:
        optimizer.zero_grad(set_to_none=True)
        out = loss(window, particles)
        out["loss_elbo"].backward()
        optimizer.step()
        _sync(device)
        return out

    return run


def measure(args: argparse.Namespace, batch: int, particles: int) -> dict[str, float]:
    """Vectorised and per-stream-loop times of one configuration, in this process."""
    device = torch.device(args.device)
    members = batch if batch > 1 else None
    pf = build(args.dim, particles, args.seed, members).to(device)
    window = _window(batch, args.window, args.dim, device)
    repeats, inner = args.repeats, max(3, args.inner // max(1, batch * particles // 10_000))
    figures = {
        "filter_step": best_median(filter_fn(pf, window, device), repeats, inner, 2) / args.window,
        "learn_window": best_median(learn_fn(pf, window, members, device), repeats, inner, 2),
    }
    looped = min(batch, args.loop_members)
    loop_step = loop_window = 0.0
    for member in range(looped):
        single = build(args.dim, particles, args.seed + 1 + member).to(device)
        one = _window(1, args.window, args.dim, device)
        loop_step += best_median(filter_fn(single, one, device), repeats, inner, 2) / args.window
        loop_window += best_median(learn_fn(single, one, None, device), repeats, inner, 2)
    figures["loop_filter_step"] = loop_step * batch / looped
    figures["loop_learn_window"] = loop_window * batch / looped
    figures["looped_members"] = looped
    if device.type == "cuda":
        figures["peak_gib"] = torch.cuda.max_memory_allocated(device) / 2**30
    else:
        figures["peak_gib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    return figures


def _child(args: argparse.Namespace) -> None:
    torch.set_num_threads(args.threads)
    print(json.dumps(measure(args, args.child[0], args.child[1])))


def _run_child(batch: int, particles: int) -> dict[str, float]:
    command = [sys.executable, __file__, *sys.argv[1:], "--child", str(batch), str(particles)]
    done = subprocess.run(command, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise RuntimeError(f"B={batch} N={particles} failed:\n{done.stderr[-2000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def _baseline_gib() -> float:
    """Resident memory of a process that has only imported the library (the floor of every figure)."""
    code = "import resource, oldpf_td.modules.nfdpf\nprint(resource.getrusage(resource.RUSAGE_SELF)[2])"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return int(done.stdout.strip()) / 2**20


def _row(particles: int, batch: int, f: dict[str, float], seconds: float) -> str:
    step, loop_step = 1e3 * f["filter_step"], 1e3 * f["loop_filter_step"]
    window, loop_window = 1e3 * f["learn_window"], 1e3 * f["loop_learn_window"]
    return (
        f"{particles:>6} {batch:>6} | {step:>9.2f} {loop_step:>9.2f} {loop_step / step:>6.1f}x | "
        f"{window:>10.1f} {loop_window:>10.1f} {loop_window / window:>6.1f}x | "
        f"{f['peak_gib']:>8.2f}   ({seconds:.0f} s)"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--threads", type=int, default=1, help="torch.set_num_threads (default 1)")
    parser.add_argument("--streams", type=int, nargs="+", default=[1, 50, 500], help="B values")
    parser.add_argument("--particles", type=int, nargs="+", default=[100, 1000], help="N values")
    parser.add_argument("--dim", type=int, default=5, help="d = d_x = d_y (default 5)")
    parser.add_argument("--window", type=int, default=10, help="window length L (default 10)")
    parser.add_argument("--loop-members", type=int, default=10, help="stand-alone filters the loop times")
    parser.add_argument("--repeats", type=int, default=3, help="repeats; the best median is kept")
    parser.add_argument("--inner", type=int, default=10, help="timed calls per repeat (fewer when large)")
    parser.add_argument("--max-gib", type=float, default=16.0, help="skip configurations above this")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--child", type=int, nargs=2, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        _child(args)
        return
    print(
        f"torch {torch.__version__}, device {args.device}, torch.set_num_threads({args.threads}) in each "
        f"configuration's own process; d = {args.dim}, window L = {args.window}, best of {args.repeats} "
        f"medians; loop over min(B, {args.loop_members}) stand-alone filters, scaled to B"
    )
    floor = _baseline_gib() if args.device == "cpu" else 0.0
    if args.device == "cpu":
        print(f"peak memory is the process's resident peak; importing the library alone: {floor:.2f} GiB")
    header = (
        f"{'N':>6} {'B':>6} | {'step ms':>9} {'loop ms':>9} {'ratio':>7} | "
        f"{'window ms':>10} {'loop ms':>10} {'ratio':>7} | {'peak GiB':>8}"
    )
    print(header)
    print("-" * len(header))
    for particles in args.particles:
        previous: tuple[int, float] | None = None
        for batch in sorted(args.streams):
            estimate = 0.0 if previous is None else floor + (previous[1] - floor) * batch / previous[0]
            if estimate > args.max_gib:
                print(f"{particles:>6} {batch:>6} | skipped: about {estimate:.1f} GiB > {args.max_gib} GiB")
                continue
            started = time.perf_counter()
            figures = _run_child(batch, particles)
            print(_row(particles, batch, figures, time.perf_counter() - started), flush=True)
            previous = (batch, figures["peak_gib"])


if __name__ == "__main__":
    main()
