"""The score of a nonlinear model, estimated online: the library against ``particles`` 0.4 and the
exact score.

    OMP_NUM_THREADS=1 python studies/sv_score_peer.py --particles-python /tmp/particles_env/bin/python

The stochastic-volatility model of ``studies/sv_convergence.py`` at its truth, one simulated
stream of ``--steps`` (seed ``--seed``). The exact score of ``log p(y_1:T)`` in
``(mu, atanh(phi), log(sigma))`` is autograd through the point-mass filter
(``volatility_log_likelihood``). The library: ``--runs`` independent bootstrap filters (members
of one ensemble, float64) of ``--particles`` particles, multinomial resampling at every step,
windows of 10 with the particles carried, each filter's window gradients summed over the stream
(the parameters held at the truth): ``paris`` (K = 2), ``recursive``, and the truncated
``stop_gradient`` and ``values``. The peer (``benchmarks/peers/particles_score.py``, in its own
environment): the same number of runs of its ``Paris`` (``Nparis = 2``) and
``Online_smooth_ON2`` collectors, the same filter. Per estimator: the mean over runs with its
standard error, each coordinate's distance to the exact score in standard errors, and the
seconds a run.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch
from sv_convergence import PRIOR_MEAN, PRIOR_VARIANCE, TRUTH, simulate
from tensordict import TensorDict

from oldpf_td.modules.filter import build_filter
from oldpf_td.modules.priors import GaussianPrior
from oldpf_td.modules.volatility import (
    VolatilityDynamics,
    VolatilityReturns,
    theta_to_unconstrained,
    volatility_log_likelihood,
)
from oldpf_td.objectives import OnlineELBOLoss

F64 = torch.float64
PEER = Path(__file__).resolve().parents[1] / "benchmarks" / "peers" / "particles_score.py"
sys.path.insert(0, str(PEER.parent))
from worker import ONE_THREAD  # noqa: E402  (the peers' one-thread settings, standard library only)


def library_scores(estimator: str, y: torch.Tensor, args: argparse.Namespace) -> torch.Tensor:
    """``(runs, 3)``: each filter's window gradients summed over the stream ``y`` ``(T,)``."""
    runs = args.runs
    dynamics = VolatilityDynamics(*TRUTH, ensemble_size=runs).double()
    prior = GaussianPrior(torch.tensor([PRIOR_MEAN], dtype=F64), torch.tensor([[PRIOR_VARIANCE]], dtype=F64))
    pf = build_filter(
        dynamics=dynamics,
        measurement=VolatilityReturns(),
        prior=prior,
        num_particles=args.particles,
        ess_threshold=1.0,
        resampler="multinomial",
    )
    options = {"backward_draws": 2} if estimator == "paris" else {}
    loss = OnlineELBOLoss(pf, ensemble_size=runs, resampling_gradient=estimator, **options)
    generator = torch.Generator().manual_seed(args.seed)
    stream = y.view(1, -1, 1).expand(runs, -1, -1)
    carried, total = None, torch.zeros(runs, 3, dtype=F64)
    for start in range(0, y.shape[0], args.window):
        window = stream[:, start : start + args.window]
        out = loss(TensorDict({"observation": window}, [runs, window.shape[1]]), carried, generator=generator)
        (grad,) = torch.autograd.grad(-out["loss_elbo"], [dynamics.raw])
        total, carried = total + grad, out["particles"]
    return total


def peer_scores(python: str, y: torch.Tensor, args: argparse.Namespace) -> dict:
    """``particles``' ``Paris`` and ``Online_smooth_ON2`` runs (its own environment)."""
    config = {
        "observations": y.tolist(),
        "theta": list(TRUTH),
        "prior": [PRIOR_MEAN, PRIOR_VARIANCE],
        "particles": args.particles,
        "runs": args.runs,
        "nparis": 2,
        "seed": args.seed,
    }
    with tempfile.NamedTemporaryFile("w", suffix=".json", delete=False) as file:
        json.dump(config, file)
    env = os.environ | ONE_THREAD
    done = subprocess.run([python, str(PEER), file.name], capture_output=True, text=True, check=True, env=env)
    Path(file.name).unlink()
    return json.loads(done.stdout.strip().splitlines()[-1])


def row(name: str, scores: torch.Tensor, exact: torch.Tensor, seconds: float) -> str:
    """One table row: mean +- s.e. per coordinate, distances in s.e., seconds a run."""
    mean, error = scores.mean(0), scores.std(0) / math.sqrt(scores.shape[0])
    z = (mean - exact) / error
    cells = ", ".join(f"{m:.3f} +- {e:.3f}" for m, e in zip(mean.tolist(), error.tolist()))
    distances = ", ".join(f"{v:+.1f}" for v in z.tolist())
    return f"| {name} | {cells} | {distances} | {seconds / scores.shape[0]:.3f} |"


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--particles-python", required=True, help="the interpreter of particles' environment")
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--runs", type=int, default=32)
    parser.add_argument("--particles", type=int, default=100)
    parser.add_argument("--window", type=int, default=10)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    torch.set_num_threads(1)
    y = simulate(TRUTH, args.steps, args.seed)
    raw = theta_to_unconstrained(torch.tensor([TRUTH], dtype=F64)).requires_grad_(True)
    (exact,) = torch.autograd.grad(
        volatility_log_likelihood(raw, y.unsqueeze(0), PRIOR_MEAN, PRIOR_VARIANCE).sum(), [raw]
    )
    exact = exact[0]
    lines = [
        f"SV at the truth {TRUTH}, T = {args.steps} (seed {args.seed}), N = {args.particles}, "
        f"{args.runs} runs, multinomial resampling every step; exact score (mu, atanh phi, log sigma): "
        + ", ".join(f"{v:.3f}" for v in exact.tolist()),
        "",
        "| estimator | mean +- s.e.: mu, atanh(phi), log(sigma) | distance to the exact score (s.e.) "
        "| seconds a run |",
        "| --- | --- | --- | --- |",
    ]
    for estimator in ("paris", "recursive", "stop_gradient", "values"):
        started = time.perf_counter()
        scores = library_scores(estimator, y, args)
        lines.append(row(f"oldpf_td `{estimator}`", scores, exact, time.perf_counter() - started))
        print(lines[-1], flush=True)
    peer = peer_scores(args.particles_python, y, args)
    for name in ("paris", "online_smooth_ON2"):
        scores = torch.tensor(peer[name]["scores"], dtype=F64)
        lines.append(row(f"particles {peer['version']} `{name}`", scores, exact, peer[name]["seconds"]))
        print(lines[-1], flush=True)
    print(lines[0])
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / f"T{args.steps}_N{args.particles}.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
