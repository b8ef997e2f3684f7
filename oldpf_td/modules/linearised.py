"""The linearised locally optimal proposal of a Gaussian transition and a Gaussian sensor.

The locally optimal proposal ``p(x_t | x_{t-1}, y_t) ∝ p(x_t | x_{t-1}) g(y_t | x_t)`` is
Gaussian and exact when the sensor is linear
(:class:`~oldpf_td.modules.learned_linear_gaussian.LinearGaussianProposal`). With a nonlinear sensor
``y = h(x) + v``, ``v ~ N(0, diag(r^2))``, :class:`LinearisedGaussianProposal` linearises
``h`` at each particle's predicted mean ``mu = m(x_{t-1})`` (one extended-Kalman update a
particle, the "EKF proposal" of Doucet, Godsill and Andrieu, 2000):

- precision ``P^{-1} = diag(q^{-2}) + H^T diag(r^{-2}) H`` with ``H = dh/dx (mu)``;
- mean ``mu + P H^T diag(r^{-2}) (y - h(mu))`` (the sensor's own residual, so an angle is
  wrapped where the sensor wraps it).

It is a proposal, not a change of model: the weights stay the exact
``p(x_t | x_{t-1}) g(y_t | x_t) / q(x_t)``, so the filter's estimates are those of the model
whatever the linearisation's error. Where the sensor is sharper than the transition (a
tracking target passing close to its sensor), it puts the particles where the likelihood is;
where it is broader, it is the transition.

The linearisation point is a constant for the gradient (``H`` is computed on a detached copy of
``mu``); the draw is reparameterised through ``mu``, ``q``, ``r`` and the residual.

>>> from oldpf_td.data.lgssm import lgssm_params
>>> from oldpf_td.modules.learned_linear_gaussian import learned_linear_gaussian
>>> q = LinearisedGaussianProposal(*learned_linear_gaussian(lgssm_params(2)))
>>> x, log_q = q.sample(torch.zeros(3, 5, 2), torch.ones(3, 2))
>>> x.shape, torch.allclose(log_q, q.log_prob(x, torch.zeros(3, 5, 2), torch.ones(3, 2)), atol=1e-5)
(torch.Size([3, 5, 2]), True)
"""

from __future__ import annotations

import torch
from torch import nn

from oldpf_td.modules.maps import check_last_dim
from oldpf_td.modules.measurement import expand_observation
from oldpf_td.modules.noise import standard_normal_log_prob

__all__ = ["LinearisedGaussianProposal"]


def _transition_parts(dynamics: nn.Module) -> tuple[nn.Module, nn.Module]:
    """``(mean_map, noise)`` of a Gaussian transition ``x_t = m(x_{t-1}) + N(0, diag(q^2))``."""
    mean_map, noise = getattr(dynamics, "mean_map", None), getattr(dynamics, "noise", None)
    if mean_map is None or getattr(dynamics, "flow", None) is not None or not hasattr(noise, "log_scale"):
        raise TypeError(
            "LinearisedGaussianProposal: dynamics must be a Gaussian transition (a FlowDynamics "
            "with a mean_map, a diagonal Gaussian noise with log_scale and no flow), got "
            f"{type(dynamics).__name__}"
        )
    return mean_map, noise


def _sensor_predict(measurement: nn.Module):
    """The noise-free sensor ``h``: the measurement's ``predict``, or its ``mean_map``."""
    predict = getattr(measurement, "predict", None) or getattr(measurement, "mean_map", None)
    if predict is None:
        raise TypeError(
            "LinearisedGaussianProposal: measurement must offer predict(x) or a mean_map (the "
            f"noise-free sensor h), got {type(measurement).__name__}"
        )
    return predict


class LinearisedGaussianProposal(nn.Module):
    """``q(x_t | x_{t-1}, y_t)``: one extended-Kalman update a particle (see the module docstring).

    The models are read, not owned (as in
    :class:`~oldpf_td.modules.learned_linear_gaussian.LinearGaussianProposal`): their parameters belong
    to the filter's dynamics and measurement, and freezing "proposal" freezes nothing.

    Args:
        dynamics: a Gaussian transition: a mean map and a diagonal Gaussian noise, no flow
            (``FlowDynamics(d, mean_map, DiagonalGaussianNoise(d), None)``).
        measurement: the sensor: ``predict(x)`` (or a ``mean_map``) ``(..., d_x) -> (..., d_y)``,
            and optionally ``residual(y, x)`` (``y - h(x)``, an angle wrapped).
        observation_std: the sensor noise's standard deviation ``r``, one number or ``(d_y,)``;
            ``None``: the measurement's ``noise`` (its ``log_scale``, learned scales followed) or its
            ``noise_std``. A sensor whose noise is not Gaussian is proposed for with the Gaussian of
            this spread; its weights stay exact.

    Raises:
        TypeError: a dynamics or measurement without the parts named above.
        ValueError: a non-positive ``observation_std``.
    """

    def __init__(
        self, dynamics: nn.Module, measurement: nn.Module, observation_std: float | torch.Tensor | None = None
    ) -> None:
        super().__init__()
        mean_map, noise = _transition_parts(dynamics)
        self.state_dim = dynamics.state_dim
        self.obs_dim = measurement.obs_dim
        self._parts = (mean_map, noise, measurement, _sensor_predict(measurement))
        self._observation_std = self._checked_std(observation_std, measurement)

    def _checked_std(self, observation_std: float | torch.Tensor | None, measurement: nn.Module):
        if observation_std is None:
            if hasattr(getattr(measurement, "noise", None), "log_scale"):
                return None
            observation_std = getattr(measurement, "noise_std", None)
            if observation_std is None:
                raise TypeError(
                    "LinearisedGaussianProposal: give observation_std, or a measurement with a diagonal "
                    f"Gaussian noise or a noise_std; {type(measurement).__name__} has neither"
                )
        std = torch.as_tensor(observation_std, dtype=torch.get_default_dtype())
        if std.dim() > 1 or std.numel() not in (1, self.obs_dim) or not bool((std > 0).all()):
            raise ValueError(
                f"observation_std: expected one positive number or ({self.obs_dim},) positive "
                f"values, got {std}"
            )
        return std.expand(self.obs_dim).clone()

    def _observation_log_scale(self, like: torch.Tensor) -> torch.Tensor:
        """``log r`` broadcasting against ``like`` ``(B, N, d_y)``."""
        if self._observation_std is None:
            return self._parts[2].noise.log_scale(like)
        return self._observation_std.to(like).log()

    def _residual(self, y: torch.Tensor, mu: torch.Tensor) -> torch.Tensor:
        measurement, predict = self._parts[2], self._parts[3]
        residual = getattr(measurement, "residual", None)
        if residual is not None:
            return residual(y, mu)
        return expand_observation(y, mu) - predict(mu)

    def _jacobian(self, mu: torch.Tensor) -> torch.Tensor:
        """``H = dh/dx`` at each row of ``mu`` ``(..., d_x)``: ``(..., d_y, d_x)``, detached.

        The sensor maps each particle alone, so the gradient of the sum of one output coordinate
        over all rows is that coordinate's row of every particle's Jacobian.
        """
        predict = self._parts[3]
        with torch.enable_grad():
            point = mu.detach().requires_grad_(True)
            h = predict(point)
            rows = [
                torch.autograd.grad(h[..., k].sum(), point, retain_graph=k + 1 < self.obs_dim)[0]
                for k in range(self.obs_dim)
            ]
        return torch.stack(rows, -2)

    def _moments(self, x_prev: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The proposal's mean ``(B, N, d_x)`` and its precision's Cholesky factor ``(B, N, d_x, d_x)``."""
        check_last_dim(x_prev, self.state_dim, "previous state")
        check_last_dim(y, self.obs_dim, "observation")
        mean_map, noise = self._parts[0], self._parts[1]
        mu = mean_map(x_prev)
        jacobian = self._jacobian(mu)
        residual = self._residual(y, mu)
        inv_q = torch.exp(-2.0 * noise.log_scale(mu)).expand_as(mu)
        inv_r = torch.exp(-2.0 * self._observation_log_scale(residual)).expand_as(residual)
        weighted = jacobian * inv_r.unsqueeze(-1)  # diag(r^-2) H
        precision = torch.diag_embed(inv_q) + jacobian.mT @ weighted
        cholesky = torch.linalg.cholesky(precision)
        information = (weighted.mT @ residual.unsqueeze(-1)).squeeze(-1)
        shift = torch.cholesky_solve(information.unsqueeze(-1), cholesky).squeeze(-1)
        return mu + shift, cholesky

    @staticmethod
    def _log_q(z: torch.Tensor, cholesky: torch.Tensor) -> torch.Tensor:
        return standard_normal_log_prob(z) + cholesky.diagonal(dim1=-2, dim2=-1).log().sum(-1)

    def sample(self, x_prev: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """One draw per row of ``x_prev`` ``(B, N, d_x)`` given ``y`` ``(B, d_y)``, with ``log q``."""
        mean, cholesky = self._moments(x_prev, y)
        z = torch.randn_like(mean)
        # x = mean + L^{-T} z has covariance (L L^T)^{-1}.
        step = torch.linalg.solve_triangular(cholesky.mT, z.unsqueeze(-1), upper=True).squeeze(-1)
        return mean + step, self._log_q(z, cholesky)

    def log_prob(self, x: torch.Tensor, x_prev: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """``log q(x | x_prev, y)`` for ``x`` of the shape of ``x_prev``."""
        check_last_dim(x, self.state_dim, "state")
        mean, cholesky = self._moments(x_prev, y)
        z = ((x - mean).unsqueeze(-2) @ cholesky).squeeze(-2)
        return self._log_q(z, cholesky)
