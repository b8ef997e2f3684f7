"""Exact Kalman filter for the linear Gaussian state-space model.

The reference against which learned filters are measured on the LGSSM task: it gives the
exact filtering means and covariances and the exact log-likelihood ``log p(y_{1:T})``.
Batched over sequences, Cholesky-based (no explicit inverse), Joseph-form covariance
update, and missing observations (all-NaN rows) handled by skipping the update.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from oldpf_td.modules.linear_gaussian import LGSSMParams

__all__ = ["KalmanResult", "kalman_filter"]

_LOG_2PI = 1.8378770664093453


@dataclass
class KalmanResult:
    """Output of :func:`kalman_filter` for ``B`` sequences of ``T`` steps.

    Attributes:
        means: filtering means ``E[x_t | y_{1:t}]``, shape ``(B, T, dx)``.
        covs: filtering covariances, shape ``(B, T, dx, dx)``.
        predicted_means: predictive means ``E[x_t | y_{1:t-1}]``, shape ``(B, T, dx)``.
        predicted_covs: predictive covariances, shape ``(B, T, dx, dx)``.
        log_likelihood_increments: ``log p(y_t | y_{1:t-1})``, shape ``(B, T)``; ``0``
            where ``y_t`` is missing.
        log_likelihood: ``log p(y_{1:T})``, the sum of the increments, shape ``(B,)``.
    """

    means: torch.Tensor
    covs: torch.Tensor
    predicted_means: torch.Tensor
    predicted_covs: torch.Tensor
    log_likelihood_increments: torch.Tensor
    log_likelihood: torch.Tensor


def _check_observations(observations: torch.Tensor, obs_dim: int) -> torch.Tensor:
    """Validate the observations; return the ``(B, T)`` mask of present rows."""
    if not isinstance(observations, torch.Tensor):
        raise ValueError(f"observations: expected a torch.Tensor, got {type(observations).__name__}")
    if not observations.is_floating_point():
        raise ValueError(f"observations: expected a floating-point tensor, got dtype {observations.dtype}")
    if observations.dim() != 3 or observations.shape[-1] != obs_dim:
        raise ValueError(f"observations: expected shape (B, T, {obs_dim}), got {tuple(observations.shape)}")
    if observations.shape[0] < 1 or observations.shape[1] < 1:
        raise ValueError(f"observations: expected B >= 1 and T >= 1, got shape {tuple(observations.shape)}")
    if torch.isinf(observations).any():
        where = torch.isinf(observations).any(-1).nonzero()[0].tolist()
        raise ValueError(f"observations: expected finite values or all-NaN rows, got inf at (b, t) = {where}")
    nan = torch.isnan(observations)
    missing = nan.all(-1)
    partial = nan.any(-1) & ~missing
    if partial.any():
        where = partial.nonzero()[0].tolist()
        raise ValueError(
            f"observations: expected rows that are fully observed or all NaN (missing), "
            f"got a partially NaN row at (b, t) = {where}"
        )
    return ~missing


def _symmetrize(m: torch.Tensor) -> torch.Tensor:
    return 0.5 * (m + m.transpose(-1, -2))


def kalman_filter(params: LGSSMParams, observations: torch.Tensor) -> KalmanResult:
    """Run the Kalman filter on a batch of observation sequences.

    The prior on ``x_0`` is ``N(m0, P0)``; step ``t = 1..T`` predicts ``x_t`` with the
    transition and updates it with ``y_t = observations[:, t - 1]``. An observation row
    that is entirely NaN is missing: the step only predicts and its log-likelihood
    increment is ``0``. The computation runs in the dtype and on the device of
    ``observations`` (``params`` are cast to them).

    Args:
        params: the model.
        observations: ``(B, T, dy)``; a single sequence must be passed as ``(1, T, dy)``.

    Returns:
        A :class:`KalmanResult`.

    Raises:
        ValueError: if ``observations`` is not 3-D with last dimension ``dy``, holds an
            inf, or has a row that is partly (not entirely) NaN.

    >>> from oldpf_td.data.lgssm import lgssm_params, simulate_lgssm
    >>> params = lgssm_params(2, variant="paper", dtype=torch.float64)
    >>> y = simulate_lgssm(params, 3, 20, generator=torch.Generator().manual_seed(0))["observation"]
    >>> res = kalman_filter(params, y)
    >>> res.means.shape, res.covs.shape, res.log_likelihood.shape
    (torch.Size([3, 20, 2]), torch.Size([3, 20, 2, 2]), torch.Size([3]))
    >>> y[0, 5] = float("nan")                    # a missing observation
    >>> kalman_filter(params, y).log_likelihood_increments[0, 5].item()
    0.0
    >>> kalman_filter(params, y[0])
    Traceback (most recent call last):
        ...
    ValueError: observations: expected shape (B, T, 2), got (20, 2)
    """
    if not isinstance(params, LGSSMParams):
        raise ValueError(f"params: expected LGSSMParams, got {type(params).__name__}")
    present = _check_observations(observations, params.obs_dim)
    p = params.to(dtype=observations.dtype, device=observations.device)
    batch, steps, dy = observations.shape
    dx = p.state_dim
    a, q, c, r = p.transition, p.transition_cov, p.emission, p.emission_cov
    eye = torch.eye(dx, dtype=observations.dtype, device=observations.device)
    # Zero the missing rows so that no NaN enters the arithmetic (nor its gradients).
    y_all = torch.where(present[..., None], observations, torch.zeros_like(observations))

    mean = p.initial_mean.expand(batch, dx)
    cov = p.initial_cov.expand(batch, dx, dx)
    out_m, out_p, pred_m, pred_p, incs = [], [], [], [], []
    for t in range(steps):
        m_pred = mean @ a.T
        p_pred = _symmetrize(a @ cov @ a.T + q)
        y = y_all[:, t]
        obs = present[:, t]

        s = _symmetrize(c @ p_pred @ c.T + r)
        chol_s = torch.linalg.cholesky(s)
        resid = y - m_pred @ c.T
        # Kalman gain K = P C^T S^{-1}, through K^T = S^{-1} (C P).
        gain = torch.cholesky_solve(c @ p_pred, chol_s).transpose(-1, -2)
        m_upd = m_pred + (gain @ resid[..., None]).squeeze(-1)
        i_kc = eye - gain @ c
        p_upd = _symmetrize(i_kc @ p_pred @ i_kc.transpose(-1, -2) + gain @ r @ gain.transpose(-1, -2))

        whitened = torch.linalg.solve_triangular(chol_s, resid[..., None], upper=False).squeeze(-1)
        log_det = 2.0 * torch.log(torch.diagonal(chol_s, dim1=-2, dim2=-1)).sum(-1)
        inc = -0.5 * (dy * _LOG_2PI + log_det + (whitened**2).sum(-1))

        mean = torch.where(obs[:, None], m_upd, m_pred)
        cov = torch.where(obs[:, None, None], p_upd, p_pred)
        inc = torch.where(obs, inc, torch.zeros_like(inc))
        out_m.append(mean)
        out_p.append(cov)
        pred_m.append(m_pred)
        pred_p.append(p_pred)
        incs.append(inc)

    increments = torch.stack(incs, dim=1)
    return KalmanResult(
        means=torch.stack(out_m, dim=1),
        covs=torch.stack(out_p, dim=1),
        predicted_means=torch.stack(pred_m, dim=1),
        predicted_covs=torch.stack(pred_p, dim=1),
        log_likelihood_increments=increments,
        log_likelihood=increments.sum(-1),
    )
