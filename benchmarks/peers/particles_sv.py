"""N. Chopin's ``particles`` (0.4) on the stochastic-volatility model, as a worker of
``benchmarks/peer_speed.py``; run under an environment that has it:

    python3 -m venv /tmp/particles_env && /tmp/particles_env/bin/pip install "numpy<2" particles==0.4

Its own ``StochVol`` model and bootstrap Feynman-Kac model, ``SMC`` with systematic resampling
once the ESS falls below ``N / 2`` (``ESSrmin=0.5``), no history, its default summaries (the
log-evidence, the ESS and the resampling flags). A request ``{"particles": N, "seed": s}``
answers the seconds of one ``run()`` over the whole series, its log-evidence and the share of
steps that resampled.
"""

from __future__ import annotations

import json
import sys
import time
from importlib.metadata import version

import numpy as np
import particles
from particles import state_space_models
from worker import serve


def main() -> None:
    config = json.loads(sys.argv[1])
    with open(config["observations"]) as file:
        observations = np.asarray(json.load(file), dtype=float)
    model = state_space_models.StochVol(mu=config["mu"], rho=config["phi"], sigma=config["sigma"])

    def handle(request: dict) -> dict:
        np.random.seed(request["seed"])
        smc = particles.SMC(
            fk=state_space_models.Bootstrap(ssm=model, data=observations),
            N=request["particles"],
            resampling="systematic",
            ESSrmin=0.5,
            store_history=False,
            verbose=False,
        )
        start = time.perf_counter()
        smc.run()
        seconds = time.perf_counter() - start
        return {
            "seconds": seconds,
            "log_evidence": float(smc.logLt),
            "resampled": float(np.mean(smc.summaries.rs_flags)),
            "version": version("particles"),
        }

    serve(handle)


if __name__ == "__main__":
    main()
