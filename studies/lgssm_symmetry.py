"""Why no observation-only objective can pin the `paper` LGSSM's latent coordinates.

    python studies/lgssm_symmetry.py [--seeds 10] [--steps 5000]

In the online `paper` model (``Q = I``, ``x_0 ~ N(0, I)``) every orthogonal ``U`` maps the
model ``(A, C)`` to ``(U A U^T, C U^T)`` with exactly the same distribution of the observations.
For each ``d`` and each angle, a rotation ``U`` by that angle in the first two coordinates is
applied; the exact Kalman filter of the rotated model is run on the true model's streams. The
table prints its log-likelihood per step (the evidence, which any ELBO estimates) beside its
final-1,000-step RMSE in the true coordinates, and the RMSE of its noise-free observation
``C_U x_hat`` against ``C x`` (a criterion the rotation leaves unchanged).
"""

from __future__ import annotations

import argparse
import dataclasses
import math

import torch

from oldpf_td.data.kalman import kalman_filter
from oldpf_td.data.lgssm import lgssm_params, simulate_lgssm


def rotation(d: int, degrees: float) -> torch.Tensor:
    """The rotation by ``degrees`` in the plane of the first two coordinates ``(d, d)``."""
    u = torch.eye(d, dtype=torch.float64)
    a = math.radians(degrees)
    u[:2, :2] = torch.tensor([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]], dtype=torch.float64)
    return u


def rotated(params, u: torch.Tensor):
    """The model in the coordinates ``x' = U x``."""
    return dataclasses.replace(params, transition=u @ params.transition @ u.T, emission=params.emission @ u.T)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--steps", type=int, default=5000)
    parser.add_argument("--dims", type=int, nargs="+", default=[2, 5, 10])
    parser.add_argument("--angles", type=float, nargs="+", default=[0, 10, 30, 60, 180])
    args = parser.parse_args()
    torch.set_num_threads(1)
    print("| d | rotation (deg) | log-likelihood / step | final-1000 RMSE | final-1000 RMSE of C x |")
    print("| --- | --- | --- | --- | --- |")
    for d in args.dims:
        truth = lgssm_params(d, "online", "paper", dtype=torch.float64)
        data = simulate_lgssm(truth, args.seeds, args.steps, generator=torch.Generator().manual_seed(0))
        y, x = data.get("observation"), data.get("state")
        for degrees in args.angles:
            model = rotated(truth, rotation(d, degrees))
            result = kalman_filter(model, y)
            rmse = (result.means - x)[:, -1000:].norm(dim=-1).mean().item()
            seen = (result.means @ model.emission.T - x @ truth.emission.T)[:, -1000:].norm(dim=-1).mean()
            evidence = result.log_likelihood.mean().item() / args.steps
            print(f"| {d} | {degrees:g} | {evidence:.4f} | {rmse:.3f} | {seen.item():.3f} |", flush=True)


if __name__ == "__main__":
    main()
