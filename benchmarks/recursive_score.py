"""Cost of the ``recursive`` and ``paris`` resampling gradients against ``values`` and ``marginal``.

The LGSSM of the paper (``lgssm_params(d, "online", "paper")``, float32) in its known linear
Gaussian form with ``A`` and both noise scales learned (``P = d^2 + 2 d`` parameters), a
bootstrap filter of N particles resampling every step, windows of L steps with the particles
carried, one stream. For each estimator it times the window's loss and its backward pass (the
online learner's work per window, without the optimiser step) and prints, per window, the
milliseconds (median over the windows), the bytes autograd saved for the backward pass (summed
over the saved tensors, an upper bound of the graph's memory), and the bytes of the carried
particle state (for ``recursive``, ``2 B N P`` floats of ``d log W / d theta`` beside the
``B N (d + 1)`` of the particles and the ``B N (d + 2)`` of ``marginal``'s cloud; for ``paris``
the same ``2 B N P`` of ``d T / d theta`` of its statistics, and the statistics themselves).
``paris`` draws ``--backward-draws`` indices per particle and step.

    OMP_NUM_THREADS=1 python benchmarks/recursive_score.py              # d = 2 and 5, N = 100, L = 10
    OMP_NUM_THREADS=1 python benchmarks/recursive_score.py --dims 5 --particles 1000 --windows 3
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from tensordict import TensorDict, TensorDictBase

from oldpf_td.data.lgssm import lgssm_params, simulate_lgssm
from oldpf_td.modules.filter import ParticleFilter, build_filter
from oldpf_td.modules.learned_linear_gaussian import learned_linear_gaussian
from oldpf_td.modules.priors import GaussianPrior
from oldpf_td.objectives import OnlineELBOLoss

ESTIMATORS = ("values", "marginal", "recursive", "paris")
LEARN = ("transition", "process_noise", "observation_noise")


def _filter(d: int, particles: int) -> ParticleFilter:
    params = lgssm_params(d, "online", "paper")
    dynamics, measurement = learned_linear_gaussian(params, learn=LEARN, noise_parameterisation="log")
    prior = GaussianPrior(params.initial_mean, params.initial_cov)
    return build_filter(
        dynamics=dynamics, measurement=measurement, prior=prior, num_particles=particles, ess_threshold=1.0
    )


class SavedBytes:
    """Sums the bytes of the tensors autograd saves for the backward pass while active."""

    def __init__(self) -> None:
        self.total = 0

    def pack(self, tensor: torch.Tensor) -> torch.Tensor:
        self.total += tensor.numel() * tensor.element_size()
        return tensor

    def hooks(self) -> torch.autograd.graph.saved_tensors_hooks:
        return torch.autograd.graph.saved_tensors_hooks(self.pack, lambda tensor: tensor)


def _bytes(particles: TensorDictBase) -> int:
    leaves = particles.values(include_nested=True, leaves_only=True)
    return sum(leaf.numel() * leaf.element_size() for leaf in leaves)


def _measure(
    estimator: str, d: int, particles: int, length: int, windows: int, draws: int
) -> tuple[float, int, int]:
    """(median ms per window, saved bytes per window, carried bytes) of one estimator."""
    torch.manual_seed(0)
    pf = _filter(d, particles)
    options = {"backward_draws": draws} if estimator == "paris" else {}
    loss = OnlineELBOLoss(pf, resampling_gradient=estimator, **options)
    y = simulate_lgssm(
        lgssm_params(d, "online", "paper"),
        1,
        length * (windows + 1),
        generator=torch.Generator().manual_seed(1),
    )["observation"]
    carried, times, saved = None, [], SavedBytes()
    for k in range(windows + 1):  # the first window warms up
        window = TensorDict({"observation": y[:, k * length : (k + 1) * length]}, [1, length])
        saved.total = 0
        tic = time.perf_counter()
        with saved.hooks():
            out = loss(window, carried)
            out["loss_elbo"].backward()
        if k:
            times.append(time.perf_counter() - tic)
        carried = out["particles"]
        pf.zero_grad(set_to_none=True)
    return 1e3 * statistics.median(times), saved.total, _bytes(carried)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--dims", type=int, nargs="+", default=[2, 5])
    parser.add_argument("--particles", type=int, default=100)
    parser.add_argument("--length", type=int, default=10)
    parser.add_argument("--windows", type=int, default=10)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--backward-draws", type=int, default=2, help="paris: K backward draws")
    parser.add_argument("--estimators", nargs="+", default=list(ESTIMATORS), choices=ESTIMATORS)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(
        f"threads {args.threads}; N = {args.particles}, windows of {args.length}, one stream, float32, "
        f"paris K = {args.backward_draws}"
    )
    print(
        "| d | P | estimator | ms per window (x values) | ms per step | saved for backward (KiB) "
        "| saved per step (KiB) | carried state (KiB) |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for d in args.dims:
        base = None
        for estimator in args.estimators:
            ms, saved, carried = _measure(
                estimator, d, args.particles, args.length, args.windows, args.backward_draws
            )
            base = base or ms
            per_step = ms / args.length
            print(
                f"| {d} | {d * d + 2 * d} | {estimator} | {ms:.1f} ({ms / base:.1f}x) | {per_step:.1f} | "
                f"{saved / 1024:,.0f} | {saved / 1024 / args.length:,.0f} | {carried / 1024:.1f} |"
            )


if __name__ == "__main__":
    main()
