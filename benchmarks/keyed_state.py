"""What the state in the data costs: ``pf(window)`` (every step's cloud under
``("next", "particles")``) against ``pf.filter(window, particles)`` (the last cloud alone).

    OMP_NUM_THREADS=1 python benchmarks/keyed_state.py [--rounds 7]

The bootstrap filter of the paper's linear Gaussian model (``lgssm_params(d)``), float32, one
window of ``L`` steps from a carried cloud, with and without gradients (forward+backward of the
window's log-evidence with respect to ``A`` and ``C``). The two forms alternate within each
round; the figure is the median over rounds, the ratio the one to read. The extra memory is the
bytes of the kept clouds (``B L N (d + 1)`` floats), exact, beside the bytes autograd saves for
the backward pass of the same window (its distinct storages:
``studies/resamplers_online.py``'s ``saved_tensor_bytes``).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch
from tensordict import TensorDict

from oldpf_td import build_filter, lgssm_params, simulate_lgssm, with_particles
from oldpf_td.modules.learned_linear_gaussian import learned_linear_gaussian
from oldpf_td.modules.priors import GaussianPrior

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "studies"))
from resamplers_online import saved_tensor_bytes  # the studies' own count

#: (d, B, N, L): the main job's size (one stream, 1,000 particles, windows of 20), many streams,
#: and the 10,000-particle reference over windows of 100.
CASES = ((4, 1, 1000, 20), (5, 64, 100, 20), (4, 1, 10000, 100))


def _filter(dim: int, num_particles: int):
    params = lgssm_params(dim)
    dynamics, measurement = learned_linear_gaussian(params)
    prior = GaussianPrior(params.initial_mean, params.initial_cov)
    return build_filter(dynamics=dynamics, measurement=measurement, prior=prior, num_particles=num_particles)


def _case(dim: int, streams: int, num_particles: int, length: int, rounds: int) -> dict[str, float]:
    pf = _filter(dim, num_particles)
    stream = simulate_lgssm(lgssm_params(dim), streams, length, generator=torch.Generator().manual_seed(0))
    window = TensorDict({"observation": stream["observation"]}, stream.batch_size)
    cloud = pf.init_particles(streams).detach()

    def tuple_form() -> torch.Tensor:
        return pf.filter(window, cloud)[0]["log_evidence"]

    def keyed_form() -> torch.Tensor:
        return pf(with_particles(window.copy(), cloud))["log_evidence"]

    times: dict[str, list[float]] = {}
    for grad in (False, True):
        for round_index in range(rounds + 1):
            for name, run in (("tuple", tuple_form), ("keyed", keyed_form)):
                tic = time.perf_counter()
                with torch.set_grad_enabled(grad):
                    evidence = run()
                    if grad:
                        evidence.sum().backward()
                if round_index:  # the first round warms up
                    times.setdefault(f"{name}_{'grad' if grad else 'nograd'}", []).append(
                        time.perf_counter() - tic
                    )
    median = {key: statistics.median(values) * 1e3 / length for key, values in times.items()}
    kept = streams * length * num_particles * (dim + 1) * 4
    saved = saved_tensor_bytes(lambda: tuple_form().sum())
    return {**median, "kept_mb": kept / 2**20, "saved_mb": saved / 2**20}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=7)
    args = parser.parse_args()
    print(f"threads {torch.get_num_threads()}, median of {args.rounds} rounds, ms a step")
    print(
        "| d, B, N, L | no grad: tuple / keyed (ratio) | grad: tuple / keyed (ratio) "
        "| clouds kept | autograd saves |"
    )
    print("| --- | --- | --- | --- | --- |")
    for dim, streams, num_particles, length in CASES:
        row = _case(dim, streams, num_particles, length, args.rounds)
        nograd = row["keyed_nograd"] / row["tuple_nograd"]
        grad = row["keyed_grad"] / row["tuple_grad"]
        print(
            f"| {dim}, {streams}, {num_particles:,}, {length} "
            f"| {row['tuple_nograd']:.3f} / {row['keyed_nograd']:.3f} ({nograd:.2f}) "
            f"| {row['tuple_grad']:.3f} / {row['keyed_grad']:.3f} ({grad:.2f}) "
            f"| {row['kept_mb']:.1f} MB | {row['saved_mb']:.1f} MB |"
        )


if __name__ == "__main__":
    main()
