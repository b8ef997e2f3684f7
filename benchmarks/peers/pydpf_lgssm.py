"""PyDPF (1.2.3) and the hand-written floor on the 5-d linear Gaussian model, as a worker of
``benchmarks/peer_speed.py``; run under an environment that has PyDPF and torch. PyDPF 1.2.3 asks
for Python >= 3.12; where only 3.11 is at hand, its pure-Python wheel installs and runs with
``--ignore-requires-python`` beside the same torch as the library's:

    python3 -m venv /tmp/pydpf_env && /tmp/pydpf_env/bin/pip install torch==2.13.0 numpy joblib pandas polars
    /tmp/pydpf_env/bin/pip install --no-deps --ignore-requires-python pydpf==1.2.3

The model is written with PyDPF's own parts: ``LinearGaussian`` dynamics and measurement,
a ``MultivariateGaussian`` prior, a ``ParticleFilter`` with its ``MultinomialResampler`` (every
step), ``LogLikelihoodFactors`` as the output. A request ``{"implementation": "pydpf" | "floor",
"streams": B, "backward": bool, "seed": s}`` answers the seconds per step of one pass (forward,
or forward and the gradient of the summed log-evidence in ``A`` and ``C``) and the summed
log-evidence.
"""

from __future__ import annotations

import json
import sys
import time
import warnings
from importlib.metadata import version

import torch
from lgssm_floor import FLOOR_ARGUMENTS, lgssm_floor
from worker import serve

with warnings.catch_warnings():
    warnings.simplefilter("ignore")  # its import warns that no GPU is found
    import pydpf


def pydpf_filter(model: dict[str, torch.Tensor], num_particles: int):
    """PyDPF's bootstrap filter of ``model``; ``(run, [A, C])`` as :func:`lgssm_floor`."""
    a = model["transition"].clone().requires_grad_(True)
    c = model["emission"].clone().requires_grad_(True)
    dim, obs_dim = a.shape[0], c.shape[0]
    generator = torch.default_generator  # its parts draw from a generator they are given
    factor = {
        key: torch.linalg.cholesky(model[key]) for key in ("transition_cov", "emission_cov", "initial_cov")
    }
    ssm = pydpf.FilteringModel(
        dynamic_model=pydpf.LinearGaussian(
            a, torch.zeros(dim), factor["transition_cov"], generator=generator
        ),
        observation_model=pydpf.LinearGaussian(
            c, torch.zeros(obs_dim), factor["emission_cov"], generator=generator
        ),
        prior_model=pydpf.MultivariateGaussian(
            model["initial_mean"], factor["initial_cov"], generator=generator
        ),
    )
    particle_filter = pydpf.ParticleFilter(pydpf.MultinomialResampler(generator), ssm)
    factors = pydpf.LogLikelihoodFactors()

    def run(y: torch.Tensor) -> torch.Tensor:
        particle_filter.update()  # its cached functions of the parameters, afresh each pass
        time_major = y.transpose(0, 1).contiguous()
        evidence = particle_filter(num_particles, y.shape[1] - 1, factors, time_major)
        return evidence.sum(0).squeeze(-1)

    return run, [a, c]


def main() -> None:
    config = json.loads(sys.argv[1])
    torch.set_num_threads(1)
    model = torch.load(config["model"])
    num_particles = config["particles"]
    implementations = {
        "floor": lgssm_floor(*(model[key] for key in FLOOR_ARGUMENTS), num_particles),
        "pydpf": pydpf_filter(model, num_particles),
    }

    def handle(request: dict) -> dict:
        run, parameters = implementations[request["implementation"]]
        y = model["observations"][str(request["streams"])]
        torch.manual_seed(request["seed"])
        start = time.perf_counter()
        if request["backward"]:
            evidence = run(y)
            torch.autograd.grad(evidence.sum(), parameters)
        else:
            with torch.no_grad():
                evidence = run(y)
        seconds = (time.perf_counter() - start) / y.shape[1]
        return {
            "seconds": seconds,
            "log_evidence": evidence.detach().sum().item(),
            "version": version("pydpf"),
        }

    serve(handle)


if __name__ == "__main__":
    main()
