"""The particle filter's log-evidence gradient against the exact Kalman gradient.

A linear Gaussian model with ``d_x = 3``, ``d_y = 2``, a non-symmetric ``A``, a correlated
process noise ``Q`` and a non-diagonal ``C``; the filter learns ``A``, ``C`` and the
observation noise's log-scale. :func:`exact_gradient` differentiates the exact Kalman
log-likelihood with autograd; :func:`estimated_gradients` runs ``E`` independent bootstrap
filters (an ensemble: one copy of the parameters each) and returns each one's gradient of
its log-evidence estimate under a resampling-gradient estimator
(:mod:`oldpf_td.modules.gradients`, or ``score``). Used by the tests and by
``benchmarks/gradient_estimators.py``.

>>> y = simulate_observations(10, seed=0)
>>> exact = exact_gradient(y)
>>> estimated = estimated_gradients(y, "stop_gradient", num_particles=200, members=2)
>>> exact.shape, estimated.shape
(torch.Size([17]), torch.Size([2, 17]))
"""

from __future__ import annotations

import torch
from tensordict import TensorDict

from oldpf_td.data.kalman import kalman_filter
from oldpf_td.data.lgssm import simulate_lgssm
from oldpf_td.modules.dynamics import FlowDynamics
from oldpf_td.modules.filter import ParticleFilter, build_filter
from oldpf_td.modules.flows import ConditionalAffineCoupling, Flow
from oldpf_td.modules.linear_gaussian import LGSSMParams
from oldpf_td.modules.maps import LinearMap
from oldpf_td.modules.measurement import GaussianMeasurement
from oldpf_td.modules.noise import DiagonalGaussianNoise, FullGaussianNoise
from oldpf_td.modules.priors import GaussianPrior
from oldpf_td.modules.resampling import Resampler
from oldpf_td.objectives import OnlineELBOLoss

__all__ = [
    "PARAMETER_GROUPS",
    "cosine",
    "estimated_gradients",
    "exact_flow_log_likelihood",
    "exact_gradient",
    "flow_bias_gradients",
    "flow_filter",
    "flow_finite_difference",
    "gradient_filter",
    "simulate_observations",
    "true_params",
]

F64 = torch.float64
#: The gradient's coordinates by parameter: ``A`` (9), ``C`` (6), the observation log-scale (2)
#: as slices of the flattened gradient. (The log-scale's raw parameter: see :func:`exact_gradient`.)
PARAMETER_GROUPS = {"A": slice(0, 9), "C": slice(9, 15), "log_scale": slice(15, 17)}


def true_params() -> LGSSMParams:
    """The model: non-symmetric ``A``, correlated ``Q``, non-diagonal ``C``, ``R = 0.25 I``."""
    A = torch.tensor([[0.8, 0.3, 0.0], [-0.2, 0.7, 0.2], [0.1, 0.0, 0.6]], dtype=F64)
    L = torch.tensor([[1.0, 0.0, 0.0], [0.5, 0.8, 0.0], [-0.3, 0.2, 0.6]], dtype=F64)
    C = torch.tensor([[1.0, 0.5, 0.0], [0.0, -0.4, 1.0]], dtype=F64)
    R = 0.25 * torch.eye(2, dtype=F64)
    return LGSSMParams(A, 0.5 * L @ L.T, C, R, torch.zeros(3, dtype=F64), torch.eye(3, dtype=F64))


def simulate_observations(steps: int, seed: int = 0) -> torch.Tensor:
    """One observation sequence ``(1, steps, 2)`` of :func:`true_params`."""
    data = simulate_lgssm(true_params(), 1, steps, generator=torch.Generator().manual_seed(seed))
    return data.get("observation")


def _models(ensemble_size: int | None):
    p = true_params()
    dynamics = FlowDynamics(
        3,
        LinearMap(3, 3, weight=p.transition, ensemble_size=ensemble_size),
        FullGaussianNoise(p.transition_cov),
    )
    noise = DiagonalGaussianNoise(
        2, p.emission_cov.diagonal().sqrt(), ensemble_size=ensemble_size, parameterisation="bounded"
    )
    measurement = GaussianMeasurement(
        3, 2, LinearMap(3, 2, weight=p.emission, ensemble_size=ensemble_size), noise
    )
    return dynamics, measurement, GaussianPrior(p.initial_mean, p.initial_cov)


def gradient_filter(
    num_particles: int, members: int | None = None, resampler: Resampler | str = "systematic"
) -> ParticleFilter:
    """A bootstrap filter of :func:`true_params` in float64 with ``A``, ``C`` and the noise learned."""
    dynamics, measurement, prior = _models(members)
    pf = build_filter(
        dynamics=dynamics,
        measurement=measurement,
        prior=prior,
        num_particles=num_particles,
        resampler=resampler,
        ess_threshold=1.0,  # every step, as the committed figures were computed
    )
    return pf.double()


def _flat(gradients: list[torch.Tensor], members: int | None) -> torch.Tensor:
    if members is None:
        return torch.cat([g.reshape(-1) for g in gradients])
    return torch.cat([g.reshape(members, -1) for g in gradients], 1)


def _parameters(pf: ParticleFilter) -> list[torch.Tensor]:
    dynamics = pf.step.module["propose"].dynamics
    measurement = pf.step.module["likelihood"].measurement
    return [dynamics.mean_map.layer.weight, measurement.mean_map.layer.weight, measurement.noise.raw]


def exact_gradient(y: torch.Tensor) -> torch.Tensor:
    """The gradient of the exact log-likelihood with respect to ``A``, ``C`` and the noise's raw
    log-scale parameter (the same parameters as the filter's), flattened ``(17,)``."""
    pf = gradient_filter(1)
    A, C, raw = _parameters(pf)
    noise = pf.step.module["likelihood"].measurement.noise
    scale = noise.scale(torch.zeros(1, 2, dtype=F64)).reshape(2)
    p = true_params()
    params = LGSSMParams(A, p.transition_cov, C, torch.diag(scale**2), p.initial_mean, p.initial_cov)
    log_likelihood = kalman_filter(params, y.to(F64)).log_likelihood.sum()
    return _flat(list(torch.autograd.grad(log_likelihood, [A, C, raw])), None)


def estimated_gradients(
    y: torch.Tensor,
    estimator: str,
    num_particles: int,
    members: int,
    resampler: Resampler | str = "systematic",
    window: int | None = None,
) -> torch.Tensor:
    """Each of ``members`` independent filters' gradient of its log-evidence estimate ``(E, 17)``.

    ``window`` splits the sequence into windows with the particles carried (detached)
    between them, as online learning does; ``None`` runs it as one window.
    """
    pf = gradient_filter(num_particles, members, resampler)
    loss = OnlineELBOLoss(pf, ensemble_size=members, resampling_gradient=estimator)
    stream = TensorDict({"observation": y.to(F64).expand(members, -1, -1)}, batch_size=[members, y.shape[1]])
    length = y.shape[1] if window is None else window
    particles, total = None, 0.0
    for start in range(0, y.shape[1], length):
        out = loss(stream[:, start : start + length], particles)
        total = total + out["loss_elbo"]
        particles = out["particles"]
    gradients = torch.autograd.grad(-total, _parameters(pf))
    return _flat(list(gradients), members)


def cosine(estimate: torch.Tensor, exact: torch.Tensor) -> torch.Tensor:
    """Cosine similarity of each row of ``estimate`` with ``exact``.

    >>> cosine(torch.tensor([[1.0, 0.0], [1.0, 1.0]]), torch.tensor([1.0, 0.0])).tolist()
    [1.0, 0.7071067690849304]
    """
    return torch.nn.functional.cosine_similarity(estimate, exact.expand_as(estimate), dim=-1)


# --- through a flow dynamics layer -------------------------------------------------------------

#: The flow's last-layer biases (two coupling blocks, ``[raw log-scale, shift]`` each): with
#: zero last-layer weights each block is the affine map ``x_trans -> x_trans exp(s) + t``, so
#: the model stays linear Gaussian and its likelihood exact at any value of these biases.
FLOW_BIAS = ((0.3, -0.4), (-0.2, 0.25, 0.15, -0.3))


def _flow_dynamics(members: int | None, biases: tuple[torch.Tensor, ...] | None = None) -> FlowDynamics:
    p = true_params()
    blocks = [ConditionalAffineCoupling(3, hidden=(4,), parity=k, ensemble_size=members) for k in (0, 1)]
    values = biases or tuple(torch.tensor(b, dtype=F64) for b in FLOW_BIAS)
    with torch.no_grad():
        for block, value in zip(blocks, values, strict=True):
            last = block.net[-1]
            last.to(F64)
            last.bias.copy_(value.expand_as(last.bias))
    mean_map = LinearMap(3, 3, weight=p.transition, learnable=False)
    return FlowDynamics(3, mean_map, FullGaussianNoise(p.transition_cov), Flow(blocks)).double()


def _flow_biases(dynamics: FlowDynamics) -> list[torch.Tensor]:
    return [block.net[-1].bias for block in dynamics.flow.blocks]


def exact_flow_log_likelihood(y: torch.Tensor, biases: tuple[torch.Tensor, ...]) -> float:
    """The exact log-likelihood of the flow dynamics model at the given last-layer biases.

    The flow ``T`` is affine there, ``T(z) = D z + c``: ``D`` and ``c`` are read off by
    probing ``T`` at ``0`` and the unit vectors. Then ``x_t = D A x_{t-1} + D e_t + c``, a
    linear Gaussian model with an offset; with ``m_t = D A m_{t-1} + c`` (``m_0 = 0``) the
    centred state ``x_t - m_t`` is a plain one observed through ``y_t - C m_t``, which the
    Kalman filter scores exactly.
    """
    dynamics = _flow_dynamics(None, biases)
    with torch.no_grad():
        probes = torch.cat([torch.zeros(1, 3, dtype=F64), torch.eye(3, dtype=F64)]).unsqueeze(0)
        mapped = dynamics.flow(probes)[0][0]
        offset, linear = mapped[0], (mapped[1:] - mapped[0]).T
        p = true_params()
        transition = linear @ p.transition
        centre, centres = torch.zeros(3, dtype=F64), []
        for _ in range(y.shape[1]):
            centre = transition @ centre + offset
            centres.append(centre)
        shifted = y.to(F64) - (torch.stack(centres) @ p.emission.T).unsqueeze(0)
        params = LGSSMParams(
            transition,
            linear @ p.transition_cov @ linear.T,
            p.emission,
            p.emission_cov,
            p.initial_mean,
            p.initial_cov,
        )
        return kalman_filter(params, shifted).log_likelihood.sum().item()


def flow_finite_difference(y: torch.Tensor, step: float = 1e-5) -> torch.Tensor:
    """Central finite differences of :func:`exact_flow_log_likelihood` in each bias ``(6,)``."""
    base = [torch.tensor(b, dtype=F64) for b in FLOW_BIAS]
    gradient = []
    for which, values in enumerate(base):
        for i in range(values.numel()):
            shifted = []
            for sign in (1.0, -1.0):
                moved = [b.clone() for b in base]
                moved[which][i] += sign * step
                shifted.append(exact_flow_log_likelihood(y, tuple(moved)))
            gradient.append((shifted[0] - shifted[1]) / (2 * step))
    return torch.tensor(gradient, dtype=F64)


def flow_filter(num_particles: int, members: int | None = None) -> ParticleFilter:
    """A bootstrap filter in float64 with the flow dynamics of :data:`FLOW_BIAS` (``A`` and ``Q``
    the model's, fixed) and the model's measurement, known."""
    p = true_params()
    noise = DiagonalGaussianNoise(
        2, p.emission_cov.diagonal().sqrt(), learnable=False, parameterisation="bounded"
    )
    measurement = GaussianMeasurement(3, 2, LinearMap(3, 2, weight=p.emission, learnable=False), noise)
    pf = build_filter(
        dynamics=_flow_dynamics(members),
        measurement=measurement,
        prior=GaussianPrior(p.initial_mean, p.initial_cov),
        num_particles=num_particles,
        resampler="systematic",
        ess_threshold=1.0,  # every step, as the committed figures were computed
    )
    return pf.double()


def flow_bias_gradients(y: torch.Tensor, estimator: str, num_particles: int, members: int) -> torch.Tensor:
    """Each of ``members`` bootstrap filters' gradient of its log-evidence estimate with respect
    to the flow's last-layer biases ``(E, 6)`` (:func:`flow_filter`)."""
    pf = flow_filter(num_particles, members)
    loss = OnlineELBOLoss(pf, ensemble_size=members, resampling_gradient=estimator)
    stream = TensorDict({"observation": y.to(F64).expand(members, -1, -1)}, batch_size=[members, y.shape[1]])
    out = loss(stream, None)
    dynamics = pf.step.module["propose"].dynamics
    return _flat(list(torch.autograd.grad(-out["loss_elbo"], _flow_biases(dynamics))), members)
