"""A hand-written torch bootstrap filter of a linear Gaussian model: the floor the library's filter
and PyDPF's are timed against. Plain torch only (no oldpf_td), so that a peer library's own
environment can run it beside the peer (``benchmarks/peer_speed.py``).

>>> import torch
>>> eye = torch.eye(2)
>>> run, parameters = lgssm_floor(0.9 * eye, eye, 0.1 * eye, 0.1 * eye, torch.zeros(2), eye, 10)
>>> run(torch.zeros(3, 5, 2)).shape, [p.shape for p in parameters]
(torch.Size([3]), [torch.Size([2, 2]), torch.Size([2, 2])])
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch

#: :func:`lgssm_floor`'s model arguments, in order (the names of the model's tensors).
FLOOR_ARGUMENTS = ("transition", "emission", "transition_cov", "emission_cov", "initial_mean", "initial_cov")


def lgssm_floor(
    transition: torch.Tensor,
    emission: torch.Tensor,
    transition_cov: torch.Tensor,
    emission_cov: torch.Tensor,
    initial_mean: torch.Tensor,
    initial_cov: torch.Tensor,
    num_particles: int,
) -> tuple[Callable[[torch.Tensor], torch.Tensor], list[torch.Tensor]]:
    """A plain torch bootstrap filter returning the summed log-evidence per stream ``(B,)``.

    ``x_t = A x_{t-1} + Q^(1/2) e``, ``y_t = C x_t + R^(1/2) e``, ``x_0 ~ N(m_0, P_0)``: propagate,
    weigh by the Gaussian likelihood (whitened by a precomputed inverse factor), estimate,
    resample multinomially (``torch.multinomial``) at every step, with no module or check in
    between. Returns ``(run, [A, C])``: ``run(y)`` on observations ``(B, T, d_y)``, and copies of
    ``A`` and ``C`` that require a gradient (what ``run``'s forward+backward differentiates).

    Args:
        transition: ``A`` ``(d_x, d_x)``.
        emission: ``C`` ``(d_y, d_x)``.
        transition_cov: ``Q``.
        emission_cov: ``R``.
        initial_mean: ``m_0``.
        initial_cov: ``P_0``.
        num_particles: ``N``.
    """
    a = transition.clone().requires_grad_(True)
    c = emission.clone().requires_grad_(True)
    dim, obs_dim = transition.shape[0], emission.shape[0]
    q_factor = torch.linalg.cholesky(transition_cov)
    r_factor = torch.linalg.cholesky(emission_cov)
    r_whitener = torch.linalg.inv(r_factor)
    r_log_norm = r_factor.diagonal().log().sum() + 0.5 * obs_dim * math.log(2 * math.pi)
    p0_factor = torch.linalg.cholesky(initial_cov)

    def run(y: torch.Tensor) -> torch.Tensor:
        batch, steps, _ = y.shape
        n = num_particles
        x = initial_mean + torch.randn(batch, n, dim) @ p0_factor.T
        log_weight = torch.full((batch, n), -math.log(n))
        evidence = []
        for t in range(steps):
            x = x @ a.T + torch.randn(batch, n, dim) @ q_factor.T
            z = (y[:, t].unsqueeze(1) - x @ c.T) @ r_whitener.T
            log_weight = log_weight - 0.5 * z.square().sum(-1) - r_log_norm
            total = torch.logsumexp(log_weight, -1)
            evidence.append(total)
            weights = torch.exp(log_weight - total.unsqueeze(-1))
            _estimate = (weights.unsqueeze(-1) * x).sum(1)
            index = torch.multinomial(weights.detach(), n, replacement=True)
            x = x.gather(1, index.unsqueeze(-1).expand(-1, -1, dim))
            log_weight = torch.full((batch, n), -math.log(n))
        return torch.stack(evidence, 1).sum(1)

    return run, [a, c]
