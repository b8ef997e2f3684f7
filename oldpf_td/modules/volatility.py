"""A nonlinear, non-Gaussian model with an exact reference: stochastic volatility.

``x`` is a log-variance that follows an AR(1), ``y`` a return whose spread it sets::

    x_t = mu + phi (x_{t-1} - mu) + sigma e_t,    y_t = exp(x_t / 2) v_t,    e_t, v_t ~ N(0, 1).

:class:`VolatilityDynamics` learns ``theta = (mu, phi, sigma)`` in unconstrained coordinates
``(mu, atanh(phi), log(sigma))`` (``|phi| < 1`` and ``sigma > 0`` for any value), one copy per
member of an ensemble, and has every method of the dynamics protocol, so that every resampling
gradient applies (``paris`` draws its backward indices by accept-reject with
:meth:`~VolatilityDynamics.max_log_prob`). :class:`VolatilityReturns` is the measurement.
:func:`volatility_log_likelihood` is the model's exact log-likelihood by the point-mass filter
(:mod:`oldpf_td.data.point_mass`), differentiable in ``theta``: the reference of the score and of
the offline maximum-likelihood estimate, as the Kalman filter is for the linear Gaussian model.

>>> import torch
>>> dynamics = VolatilityDynamics(mu=-1.0, phi=0.95, sigma=0.3)
>>> [round(v, 4) for v in dynamics.theta().tolist()]
[-1.0, 0.95, 0.3]
>>> dynamics.sample(torch.zeros(2, 5, 1)).shape
torch.Size([2, 5, 1])
>>> VolatilityReturns().log_prob(torch.ones(2, 1), torch.zeros(2, 5, 1)).shape
torch.Size([2, 5])
"""

from __future__ import annotations

import math

import torch
from torch import nn

from oldpf_td.data.point_mass import point_mass_log_likelihood
from oldpf_td.modules.nets import ensemble_view, member_parameter
from oldpf_td.modules.noise import standard_normal_log_prob

__all__ = [
    "VolatilityDynamics",
    "VolatilityReturns",
    "simulate_volatility",
    "theta_to_unconstrained",
    "unconstrained_to_theta",
    "volatility_log_likelihood",
]

_LOG_2PI = math.log(2 * math.pi)


def theta_to_unconstrained(theta: torch.Tensor) -> torch.Tensor:
    """``(..., 3)`` ``(mu, phi, sigma)`` to the learned ``(mu, atanh(phi), log(sigma))``.

    Args:
        theta: ``(..., 3)``, ``|phi| < 1`` and ``sigma > 0``.

    >>> theta_to_unconstrained(torch.tensor([0.0, 0.0, 1.0])).tolist()
    [0.0, 0.0, 0.0]
    """
    return torch.stack([theta[..., 0], theta[..., 1].atanh(), theta[..., 2].log()], -1)


def unconstrained_to_theta(raw: torch.Tensor) -> torch.Tensor:
    """``(..., 3)`` learned ``(mu, atanh(phi), log(sigma))`` back to ``(mu, phi, sigma)``.

    Args:
        raw: ``(..., 3)`` unconstrained values.

    >>> unconstrained_to_theta(torch.zeros(3)).tolist()
    [0.0, 0.0, 1.0]
    """
    return torch.stack([raw[..., 0], raw[..., 1].tanh(), raw[..., 2].exp()], -1)


class VolatilityDynamics(nn.Module):
    """The log-variance's AR(1), ``x_t = mu + phi (x_{t-1} - mu) + sigma e``, learned.

    Args:
        mu: the long-run mean; a float, or ``(E,)`` per member.
        phi: the persistence, in ``(-1, 1)``; the same shapes.
        sigma: the innovation's standard deviation, positive; the same shapes.
        ensemble_size: independent copies ``E`` (``None``: one model); the leading batch
            dimension is then ``E`` groups of ``B / E`` streams (``docs/many-streams.md``).
        learnable: whether ``theta`` learns.

    Raises:
        ValueError: ``phi`` outside ``(-1, 1)`` or ``sigma`` not positive, or per-member values
            whose number is not ``E``.
    """

    state_dim = 1

    def __init__(
        self,
        mu: float | torch.Tensor,
        phi: float | torch.Tensor,
        sigma: float | torch.Tensor,
        ensemble_size: int | None = None,
        learnable: bool = True,
    ) -> None:
        super().__init__()
        values = (torch.as_tensor(v, dtype=torch.float64) for v in (mu, phi, sigma))
        theta = torch.stack(torch.broadcast_tensors(*values), -1)
        if not bool((theta[..., 1].abs() < 1).all()) or not bool((theta[..., 2] > 0).all()):
            raise ValueError(
                f"phi: expected values in (-1, 1) and sigma positive, got theta {theta.tolist()}"
            )
        raw = theta_to_unconstrained(theta).to(torch.get_default_dtype())  # the transform in float64
        if raw.dim() == 2:
            if ensemble_size is None or raw.shape[0] != ensemble_size:
                raise ValueError(
                    f"mu, phi, sigma: {raw.shape[0]} values per parameter need "
                    f"ensemble_size={raw.shape[0]}, got {ensemble_size}"
                )
            parameter = nn.Parameter(raw.clone())
        else:
            parameter = member_parameter(raw, ensemble_size)
        self.ensemble_size = ensemble_size
        if learnable:
            self.raw = parameter
        else:
            self.register_buffer("raw", parameter.detach())

    def theta(self) -> torch.Tensor:
        """``(mu, phi, sigma)``: ``(3,)``, or ``(E, 3)`` for an ensemble, detached."""
        return unconstrained_to_theta(self.raw.detach())

    def _rows(self, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``mu``, ``phi``, ``log sigma``, each ``(B, 1, 1)`` (or scalars)."""
        raw = ensemble_view(self.raw, self.ensemble_size, like, 1)
        return raw[..., 0:1], raw[..., 1:2].tanh(), raw[..., 2:3]

    def _mean(self, x_prev: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mu, phi, log_sigma = self._rows(x_prev)
        return mu + phi * (x_prev - mu), log_sigma

    def sample(self, x_prev: torch.Tensor) -> torch.Tensor:
        """A reparameterised draw of ``x_t`` for each particle, ``(B, N, 1)``."""
        mean, log_sigma = self._mean(x_prev)
        return mean + log_sigma.exp() * torch.randn_like(x_prev)

    def log_prob(self, x: torch.Tensor, x_prev: torch.Tensor) -> torch.Tensor:
        """``log p(x[b, i] | x_prev[b, i])``, ``(B, N)``."""
        mean, log_sigma = self._mean(x_prev)
        return standard_normal_log_prob((x - mean) * torch.exp(-log_sigma)) - log_sigma.squeeze(-1)

    def pairwise_log_prob(self, x: torch.Tensor, x_prev: torch.Tensor) -> torch.Tensor:
        """``log p(x[b, i] | x_prev[b, j])`` for every pair, ``(B, N, M)``."""
        mean, log_sigma = self._mean(x_prev)  # (B, M, 1)
        z = (x - mean.transpose(1, 2)) * torch.exp(-log_sigma)  # (B, N, 1) - (B, 1, M)
        return -0.5 * (z.square() + _LOG_2PI) - log_sigma

    def max_log_prob(self, x: torch.Tensor) -> torch.Tensor:
        """The density's peak over ``x_prev``, ``-log sigma - log(2 pi) / 2``, ``(B, N)``."""
        _, _, log_sigma = self._rows(x)
        return (-log_sigma - 0.5 * _LOG_2PI).squeeze(-1).expand(x.shape[:2])


class VolatilityReturns(nn.Module):
    """``y_t = exp(x_t / 2) v``: ``log p(y | x) = -(log 2 pi + x + y^2 exp(-x)) / 2``."""

    state_dim, obs_dim = 1, 1

    def log_prob(self, y: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """``(B, N)`` for ``y`` ``(B, 1)`` and ``x`` ``(B, N, 1)``."""
        return (-0.5 * (_LOG_2PI + x + y.unsqueeze(1).square() * torch.exp(-x))).squeeze(-1)


def simulate_volatility(
    theta: tuple[float, float, float],
    steps: int,
    prior_mean: float,
    prior_variance: float,
    generator: torch.Generator,
) -> torch.Tensor:
    """One stream ``(steps,)`` of returns at ``theta = (mu, phi, sigma)``, float64, in the
    library's convention: ``x_0`` from the Gaussian prior, the first return at ``x_1``.

    Args:
        theta: ``(mu, phi, sigma)``.
        steps: ``T``.
        prior_mean: the mean of ``x_0``.
        prior_variance: its variance.
        generator: where the state's and the returns' noises come from (``2 (T + 1)`` draws).

    >>> simulate_volatility((-1.0, 0.95, 0.3), 4, -1.0, 1.0, torch.Generator().manual_seed(0)).shape
    torch.Size([4])
    """
    mu, phi, sigma = theta
    noise = torch.randn(2, steps + 1, generator=generator, dtype=torch.float64)
    x = prior_mean + math.sqrt(prior_variance) * noise[0, 0].item()
    returns = torch.empty(steps, dtype=torch.float64)
    for t in range(steps):
        x = mu + phi * (x - mu) + sigma * noise[0, t + 1].item()
        returns[t] = math.exp(x / 2) * noise[1, t + 1]
    return returns


def volatility_log_likelihood(
    raw: torch.Tensor,
    returns: torch.Tensor,
    prior_mean: float,
    prior_variance: float,
    points: int = 300,
    bounds: tuple[float, float] = (-9.0, 7.0),
) -> torch.Tensor:
    """``(E,)``: the exact ``log p(y_1:T)`` of each stream by the point-mass filter (float64).

    Args:
        raw: ``(E, 3)`` unconstrained ``(mu, atanh(phi), log(sigma))`` per stream
            (:func:`theta_to_unconstrained`); differentiable.
        returns: ``(E, T)``.
        prior_mean: the mean of ``x_0`` (a Gaussian prior).
        prior_variance: its variance.
        points: grid points.
        bounds: the grid's ends, in log-variance.

    >>> raw = theta_to_unconstrained(torch.tensor([[-1.0, 0.95, 0.3]], dtype=torch.float64))
    >>> y = torch.tensor([[0.5, -0.2, 1.1]], dtype=torch.float64)
    >>> coarse, fine = (volatility_log_likelihood(raw, y, -1.0, 1.0, points) for points in (300, 1200))
    >>> bool((coarse - fine).abs() < 1e-9)
    True
    """
    mu, phi, log_sigma = raw[:, 0:1, None], raw[:, 1:2, None].tanh(), raw[:, 2:3, None]

    def transition(grid: torch.Tensor) -> torch.Tensor:
        z = (grid.view(1, 1, -1) - mu - phi * (grid.view(1, -1, 1) - mu)) * torch.exp(-log_sigma)
        return -0.5 * (z.square() + _LOG_2PI) - log_sigma

    def observation(y: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
        return -0.5 * (_LOG_2PI + grid + y.unsqueeze(-1).square() * torch.exp(-grid))

    def prior(grid: torch.Tensor) -> torch.Tensor:
        return -0.5 * ((grid - prior_mean) ** 2 / prior_variance + math.log(2 * math.pi * prior_variance))

    grid = torch.linspace(*bounds, points, dtype=torch.float64)
    return point_mass_log_likelihood(transition, observation, prior, returns.double(), grid)
