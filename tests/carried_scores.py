"""Helpers of the carried-score tests (``recursive`` and ``paris``): an LGSSM filter whose
transition and noise scales learn, the window gradients summed over a stream, and the exact
score by autograd through the Kalman filter."""

from __future__ import annotations

import torch
from tensordict import TensorDict

from oldpf_td.data.kalman import kalman_filter
from oldpf_td.modules.defensive import IndependentGaussian, MixtureProposal, TransitionProposal
from oldpf_td.modules.filter import ParticleFilter, build_filter
from oldpf_td.modules.learned_linear_gaussian import learned_linear_gaussian
from oldpf_td.modules.linear_gaussian import LGSSMParams
from oldpf_td.modules.priors import GaussianPrior
from oldpf_td.objectives import OnlineELBOLoss

F64 = torch.float64
LEARN = ("transition", "process_noise", "observation_noise")


def params_of(lgssm) -> LGSSMParams:
    """The conftest's LGSSM at d_x = d_y = 2."""
    return lgssm(2, 2)


def lgssm_filter(
    params: LGSSMParams,
    num_particles: int,
    ess_threshold: float = 1.0,
    ensemble_size: int | None = None,
    defensive: bool = False,
) -> ParticleFilter:
    """A float64 filter of ``params`` learning the transition and both noise scales."""
    dynamics, measurement = learned_linear_gaussian(
        params, ensemble_size, learn=LEARN, noise_parameterisation="log"
    )
    dynamics, measurement = dynamics.double(), measurement.double()
    proposal = None
    if defensive:
        broad = IndependentGaussian(torch.zeros(2, dtype=F64), torch.full((2,), 5.0, dtype=F64))
        proposal = MixtureProposal(TransitionProposal(dynamics), broad, fraction=0.2)
    prior = GaussianPrior(params.initial_mean, params.initial_cov).double()
    return build_filter(
        dynamics=dynamics,
        measurement=measurement,
        prior=prior,
        num_particles=num_particles,
        proposal=proposal,
        ess_threshold=ess_threshold,
    )


def learned(pf: ParticleFilter) -> list[torch.Tensor]:
    """The filter's learnable parameters, in order."""
    return [p for p in pf.parameters() if p.requires_grad]


def flat(gradients) -> torch.Tensor:
    """The gradients concatenated into one vector."""
    return torch.cat([g.reshape(-1) for g in gradients])


def windowed(loss: OnlineELBOLoss, y: torch.Tensor, length: int, seed: int) -> list[torch.Tensor]:
    """The window gradients of ``loss``, summed up to the end of each window (fixed parameters)."""
    parameters = learned(loss.particle_filter)
    generator = torch.Generator().manual_seed(seed)
    particles, total, sums = None, 0.0, []
    for start in range(0, y.shape[1], length):
        window = TensorDict({"observation": y[:, start : start + length]}, [y.shape[0], length])
        out = loss(window, particles, generator=generator)
        total = total + flat(torch.autograd.grad(-out["loss_elbo"], parameters))
        particles = out["particles"]
        assert all(
            torch.isfinite(particles[key]).all() for key in particles.keys() if key.startswith("score")
        )
        assert torch.isfinite(total).all()
        sums.append(total)
    return sums


def kalman_scores(pf: ParticleFilter, params: LGSSMParams, y: torch.Tensor, ends) -> list[torch.Tensor]:
    """Autograd through the Kalman log-likelihood of ``y[:, :t]`` (the library's convention:
    the prior is on ``x_0``, ``y_1`` is weighed at ``x_1``) for the filter's parameters."""
    dynamics, measurement = pf.step.module["propose"].dynamics, pf.step.module["likelihood"].measurement
    scores = []
    for end in ends:
        model = LGSSMParams(
            transition=dynamics.mean_map.layer.weight,
            transition_cov=torch.diag_embed(dynamics.noise.member_log_scale()[0].mul(2.0).exp()),
            emission=params.emission,
            emission_cov=torch.diag_embed(measurement.noise.member_log_scale()[0].mul(2.0).exp()),
            initial_mean=params.initial_mean,
            initial_cov=params.initial_cov,
        )
        log_likelihood = kalman_filter(model, y[:, :end]).log_likelihood.sum()
        scores.append(flat(torch.autograd.grad(log_likelihood, learned(pf))))
    return scores


def errors(estimate: torch.Tensor, exact: torch.Tensor) -> tuple[float, float]:
    """The cosine between ``estimate`` and ``exact`` and the relative error of the norm."""
    cosine = torch.nn.functional.cosine_similarity(estimate, exact, 0).item()
    return cosine, ((estimate - exact).norm() / exact.norm()).item()
