"""N. Chopin's ``particles`` (0.4) estimating the score of the stochastic-volatility model by
online smoothing, the peer of ``studies/sv_score_peer.py``; run under an environment that has it:

    python3 -m venv /tmp/particles_env && /tmp/particles_env/bin/pip install "numpy<2" particles==0.4
    /tmp/particles_env/bin/python benchmarks/peers/particles_score.py CONFIG.json

The model is the library's (``oldpf_td.modules.volatility``) in ``particles``' convention: its
``x_0`` is the library's ``x_1``, the first state that sees an observation, so its initial
distribution is the library's prior pushed one step through the dynamics. The score of
``log p(y_1:T)`` in the learned coordinates ``(mu, atanh(phi), log(sigma))`` is the smoothing
expectation of an additive function (Fisher's identity), whose terms ``add_func`` gives; the
collectors ``Paris`` (``Nparis`` backward draws, hybrid accept-reject) and ``Online_smooth_ON2``
(the O(N^2) forward recursion) compute it online. A bootstrap filter resampling at every step
(``ESSrmin=1``, multinomial). The config: ``{"observations": [...], "theta": [mu, phi, sigma],
"prior": [mean, variance], "particles": N, "runs": R, "nparis": K, "seed": s}``; the output, one
JSON line: per collector, the ``R`` final score estimates and the seconds of all runs.
"""

from __future__ import annotations

import json
import sys
import time
from importlib.metadata import version

import numpy as np
import particles
from particles import collectors, distributions, state_space_models


class LibraryVolatility(state_space_models.StateSpaceModel):
    """``x_t = mu + phi (x_{t-1} - mu) + sigma e``, ``y_t = exp(x_t / 2) v``; ``PX0`` is the
    library's ``x_1``: ``N(mu + phi (m0 - mu), phi^2 v0 + sigma^2)``."""

    default_params = {"mu": -1.0, "phi": 0.95, "sigma": 0.3, "m0": -1.0, "v0": 1.0}  # noqa: RUF012 (particles' API)

    def _first(self) -> tuple[float, float]:
        return self.mu + self.phi * (self.m0 - self.mu), self.phi**2 * self.v0 + self.sigma**2

    def PX0(self):  # noqa: N802 (particles' names)
        mean, variance = self._first()
        return distributions.Normal(loc=mean, scale=np.sqrt(variance))

    def PX(self, t, xp):  # noqa: N802
        return distributions.Normal(loc=self.mu + self.phi * (xp - self.mu), scale=self.sigma)

    def PY(self, t, xp, x):  # noqa: N802
        return distributions.Normal(loc=0.0, scale=np.exp(0.5 * x))

    def upper_bound_log_pt(self, t):
        return -np.log(self.sigma) - 0.5 * np.log(2 * np.pi)

    def score_term(self, t, xp, x):
        """The additive function's term ``(..., 3)``: the gradient of ``log p(x_1)`` at ``t = 0``,
        of ``log p(x_t | x_{t-1})`` after, in ``(mu, atanh(phi), log(sigma))``."""
        mu, phi, sigma = self.mu, self.phi, self.sigma
        if t == 0:
            mean, variance = self._first()
            d_mean = (x - mean) / variance
            d_variance = 0.5 * ((x - mean) ** 2 / variance**2 - 1 / variance)
            d_mu = d_mean * (1 - phi)
            d_phi = d_mean * (self.m0 - mu) + d_variance * 2 * phi * self.v0
            d_log_sigma = d_variance * 2 * sigma**2
        else:
            residual = x - mu - phi * (xp - mu)
            d_mu = residual / sigma**2 * (1 - phi)
            d_phi = residual / sigma**2 * (xp - mu)
            d_log_sigma = residual**2 / sigma**2 - 1
            d_mu, d_phi, d_log_sigma = np.broadcast_arrays(d_mu, d_phi, d_log_sigma)
        return np.stack([d_mu, d_phi * (1 - phi**2), d_log_sigma], axis=-1)


class BootstrapScore(state_space_models.Bootstrap):
    """The bootstrap Feynman-Kac model with the score's additive function."""

    def add_func(self, t, xp, x):
        return self.ssm.score_term(t, xp, x)


def main() -> None:
    with open(sys.argv[1]) as file:
        config = json.load(file)
    mu, phi, sigma = config["theta"]
    m0, v0 = config["prior"]
    model = LibraryVolatility(mu=mu, phi=phi, sigma=sigma, m0=m0, v0=v0)
    data = np.asarray(config["observations"], dtype=float)
    np.random.seed(config["seed"])
    out = {"version": version("particles")}
    for name, make in (
        ("paris", lambda: collectors.Paris(Nparis=config["nparis"])),
        ("online_smooth_ON2", collectors.Online_smooth_ON2),
    ):
        scores, start = [], time.perf_counter()
        for _ in range(config["runs"]):
            smc = particles.SMC(
                fk=BootstrapScore(ssm=model, data=data),
                N=config["particles"],
                resampling="multinomial",
                ESSrmin=1.0,
                store_history=False,
                verbose=False,
                collect=[make()],
            )
            smc.run()
            scores.append(np.asarray(getattr(smc.summaries, name)[-1]).tolist())  # the score at T
        out[name] = {"scores": scores, "seconds": time.perf_counter() - start}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
