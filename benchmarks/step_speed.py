"""Speed of one NF-DPF filter step on the CPU (figures, not a timed test).

Run from the repository root::

    .venv/bin/python benchmarks/step_speed.py [--threads 1] [--repeats 7] [--particles 100] [--dim 5]

It builds ``nf_dpf(d, d, GaussianPrior(0, I), num_particles=N)`` and prints, for
``B = 1, 64, 256`` streams, the time of one filter step (``pf.step`` on a
prepared root TensorDict) without and with autograd, and of the forward and
backward pass of a 10-step window ``OnlineELBOLoss``, per step, with the ratio
to ``B = 1`` side by side. Then the time of each module of ``pf.step`` called
alone, at ``B = 1``. Every figure is the best, over ``--repeats`` repeats, of
the median of ``--inner`` timed calls (``time.perf_counter``) after a warm-up
(fewer calls, and fewer repeats for the ELBO, at the larger batches).
``--profile`` adds a cProfile listing of the no-grad step at ``B = 1``.
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import statistics
import time
from collections.abc import Callable

import torch
from tensordict import TensorDict

from oldpf_td.modules.filter import ParticleFilter
from oldpf_td.modules.nfdpf import nf_dpf
from oldpf_td.modules.priors import GaussianPrior
from oldpf_td.objectives import OnlineELBOLoss

WINDOW = 10


def best_median(fn: Callable[[], object], repeats: int, inner: int, warmup: int) -> float:
    """Best over ``repeats`` of the median of ``inner`` timed calls of ``fn``, in seconds."""
    for _ in range(warmup):
        fn()
    medians = []
    for _ in range(repeats):
        samples = []
        for _ in range(inner):
            start = time.perf_counter()
            fn()
            samples.append(time.perf_counter() - start)
        medians.append(statistics.median(samples))
    return min(medians)


def build(dim: int, particles: int, seed: int, ensemble_size: int | None = None) -> ParticleFilter:
    """An NF-DPF with ``d_x = d_y = dim`` and perturbed parameters (``ensemble_size`` members)."""
    torch.manual_seed(seed)
    prior = GaussianPrior(torch.zeros(dim), torch.eye(dim))
    pf = nf_dpf(dim, dim, prior, num_particles=particles, ensemble_size=ensemble_size, ess_threshold=1.0)
    # The flows and residual MLPs start at the identity (zero last layers); perturb
    # every parameter so that no block is trivial (the cost is the same either way).
    with torch.no_grad():
        for p in pf.parameters():
            if p.requires_grad:
                p.add_(0.1 * torch.randn_like(p))
    return pf


def prepared_root(pf: ParticleFilter, batch: int, dim: int) -> TensorDict:
    """A root TensorDict after one step: every key any module of the step reads is present."""
    root = TensorDict(
        {"particles": pf.init_particles(batch), "observation": torch.randn(batch, dim)}, batch_size=[batch]
    )
    with torch.no_grad():
        return pf.step(root)


def step_fn(pf: ParticleFilter, root: TensorDict, grad: bool) -> Callable[[], object]:
    """One filter step from fixed (detached) particles, with or without autograd."""
    particles = root.get("particles").detach()

    def run() -> object:
        root.set("particles", particles)
        with torch.set_grad_enabled(grad):
            return pf.step(root)

    return run


def elbo_fn(pf: ParticleFilter, batch: int, dim: int) -> Callable[[], object]:
    """Forward and backward of a 10-step window ELBO from fixed carried particles."""
    loss = OnlineELBOLoss(pf)
    window = TensorDict({"observation": torch.randn(batch, WINDOW, dim)}, batch_size=[batch, WINDOW])
    particles = pf.init_particles(batch)

    def run() -> object:
        pf.zero_grad(set_to_none=True)
        out = loss(window, particles)
        out["loss_elbo"].backward()
        return out

    return run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--threads", type=int, default=1, help="torch.set_num_threads (default 1)")
    parser.add_argument("--repeats", type=int, default=7, help="repeats; the best median is kept")
    parser.add_argument("--inner", type=int, default=50, help="timed calls per repeat (ELBO: a fifth)")
    parser.add_argument("--particles", type=int, default=100, help="N")
    parser.add_argument("--dim", type=int, default=5, help="d = d_x = d_y")
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 64, 256], help="B values")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--profile", action="store_true", help="cProfile the no-grad step at B = 1")
    args = parser.parse_args()

    torch.set_num_threads(args.threads)
    print(
        f"torch {torch.__version__}, torch.set_num_threads({args.threads}) -> {torch.get_num_threads()} "
        f"intra-op thread(s); N = {args.particles}, d = {args.dim}, "
        f"best of {args.repeats} medians of {args.inner} calls"
    )
    pf = build(args.dim, args.particles, args.seed)
    warmup = max(5, args.inner // 5)
    elbo_inner = max(3, args.inner // 5)

    rows: dict[str, dict[int, float]] = {"step, no_grad": {}, "step, grad": {}, "ELBO fwd+bwd / step": {}}
    for batch in args.batches:
        # Fewer calls for the larger batches: each call is longer, and less noisy.
        scale = max(1, batch // 16)
        inner, elbo_calls = max(5, args.inner // scale), max(3, elbo_inner // scale)
        root = prepared_root(pf, batch, args.dim)
        rows["step, no_grad"][batch] = best_median(step_fn(pf, root, False), args.repeats, inner, warmup)
        rows["step, grad"][batch] = best_median(step_fn(pf, root, True), args.repeats, inner, warmup)
        elbo_repeats = args.repeats if scale == 1 else max(3, args.repeats // 2)
        rows["ELBO fwd+bwd / step"][batch] = (
            best_median(elbo_fn(pf, batch, args.dim), elbo_repeats, elbo_calls, 1) / WINDOW
        )

    first = args.batches[0]
    header = f"{'ms per step':<22}" + "".join(f"{f'B={b}':>10}" for b in args.batches)
    header += "".join(f"{f'B={b}/B={first}':>13}" for b in args.batches[1:])
    print()
    print(header)
    for name, times in rows.items():
        line = f"{name:<22}" + "".join(f"{1e3 * times[b]:>10.3f}" for b in args.batches)
        line += "".join(f"{times[b] / times[first]:>12.2f}x" for b in args.batches[1:])
        print(line)

    for grad in (False, True):
        root = prepared_root(pf, first, args.dim)
        print(f"\nper module of pf.step, B = {first}, {'grad' if grad else 'no_grad'} (ms)")
        total = 0.0
        modules = pf.step.module  # a ModuleDict from build_filter (a ModuleList when built from a list)
        named = modules.items() if isinstance(modules, torch.nn.ModuleDict) else enumerate(modules)
        for name, module in named:

            def call(module=module, root=root, grad=grad) -> object:
                with torch.set_grad_enabled(grad):
                    return module(root)

            seconds = best_median(call, args.repeats, args.inner, warmup)
            total += seconds
            print(f"  {name!s:<12}{1e3 * seconds:>8.3f}")
        print(f"  {'sum':<12}{1e3 * total:>8.3f}")

    if args.profile:
        run = step_fn(pf, prepared_root(pf, first, args.dim), False)
        profiler = cProfile.Profile()
        profiler.enable()
        for _ in range(500):
            run()
        profiler.disable()
        print("\ncProfile of 500 no-grad steps at B = 1")
        pstats.Stats(profiler).sort_stats("tottime").print_stats(25)


if __name__ == "__main__":
    main()
