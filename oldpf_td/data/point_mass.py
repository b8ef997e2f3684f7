"""An exact reference for models with a one-dimensional state: the point-mass (grid) filter.

Where the Kalman filter is the reference of a linear Gaussian model, a model whose state is a
scalar has one too: the filtering density on ``G`` equally spaced points, the prediction
integrated by the trapezoid rule of the transition density, the update by the observation
density, each step's normaliser the evidence increment. For densities smooth on the grid's
scale the error falls faster than any power of the spacing (the trapezoid rule on decaying
smooth integrands), so a few hundred points give the log-likelihood to rounding; compare with
a grid several times finer to see it. It is differentiable in the model's parameters, so
autograd through it gives the exact score, and LBFGS on it the offline maximum-likelihood
estimate. Cost: ``O(T G^2)`` a stream.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

__all__ = ["point_mass_log_likelihood"]

#: ``log p(x_to | x_from)`` on the grid: ``(G,)`` points to ``(E, G_from, G_to)``.
TransitionLogDensity = Callable[[torch.Tensor], torch.Tensor]
#: ``log p(y_t | x)`` for every step and point: ``(E, T)`` observations and ``(G,)`` points to ``(E, T, G)``.
ObservationLogDensity = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def point_mass_log_likelihood(
    transition_log_density: TransitionLogDensity,
    observation_log_density: ObservationLogDensity,
    prior_log_density: Callable[[torch.Tensor], torch.Tensor],
    observations: torch.Tensor,
    grid: torch.Tensor,
) -> torch.Tensor:
    """``(E,)``: ``log p(y_1:T)`` of each stream by the point-mass filter on ``grid``.

    The library's convention (``docs/model-protocol.md``): the prior is that of ``x_0``, and the
    first observation is weighed at ``x_1``. The grid must cover where the filtering densities
    live: mass beyond its ends is lost (the log-likelihood comes out too low).

    Args:
        transition_log_density: ``grid -> (E, G, G)``, ``[e, i, j] = log p(x_1 = grid[j] |
            x_0 = grid[i])`` for stream ``e``'s parameters.
        observation_log_density: ``(observations, grid) -> (E, T, G)``.
        prior_log_density: ``grid -> (G,)``, ``log p(x_0)``.
        observations: ``(E, T)``, one scalar observation a step.
        grid: ``(G,)`` equally spaced points, increasing.

    Raises:
        ValueError: a grid that is not 1-d, increasing and equally spaced, or shapes that
            disagree.

    >>> import math
    >>> grid = torch.linspace(-12.0, 12.0, 241, dtype=torch.float64)
    >>> def gaussian(z, var):
    ...     return -0.5 * (z**2 / var + math.log(2 * math.pi * var))
    >>> y = torch.tensor([[0.3, -1.2]], dtype=torch.float64)
    >>> value = point_mass_log_likelihood(
    ...     lambda g: gaussian(g[None, None, :] - 0.9 * g[None, :, None], 0.5),  # x_t = 0.9 x + N(0, .5)
    ...     lambda y, g: gaussian(y[..., None] - g, 0.2),  # y_t = x_t + N(0, 0.2)
    ...     lambda g: gaussian(g, 1.0),  # x_0 ~ N(0, 1)
    ...     y,
    ...     grid,
    ... )
    >>> from oldpf_td import LGSSMParams, kalman_filter
    >>> eye = torch.eye(1, dtype=torch.float64)
    >>> exact = kalman_filter(
    ...     LGSSMParams(0.9 * eye, 0.5 * eye, eye, 0.2 * eye, torch.zeros(1, dtype=torch.float64), eye),
    ...     y.unsqueeze(-1),
    ... ).log_likelihood
    >>> bool(torch.allclose(value, exact, atol=1e-10))
    True
    """
    _check_grid(grid)
    if observations.dim() != 2:
        raise ValueError(f"observations: expected shape (E, T), got {tuple(observations.shape)}")
    spacing = grid[1] - grid[0]
    kernel = transition_log_density(grid).exp() * spacing
    streams, points = observations.shape[0], grid.shape[0]
    if kernel.shape != (streams, points, points):
        raise ValueError(
            f"transition_log_density: expected shape ({streams}, {points}, {points}) (E, G, G), "
            f"got {tuple(kernel.shape)}"
        )
    log_g = observation_log_density(observations, grid)
    if log_g.shape != (*observations.shape, points):
        raise ValueError(
            f"observation_log_density: expected shape {(*observations.shape, points)} (E, T, G), "
            f"got {tuple(log_g.shape)}"
        )
    top = log_g.max(-1, keepdim=True).values
    g = torch.exp(log_g - top)
    p = (prior_log_density(grid).exp() * spacing).expand(streams, points).unsqueeze(1)  # (E, 1, G)
    total = top.squeeze(-1).sum(-1)
    for t in range(observations.shape[1]):
        joint = (p @ kernel) * g[:, t : t + 1]
        norm = joint.sum(-1, keepdim=True)
        total = total + norm.log().view(-1)
        p = joint / norm
    return total


def _check_grid(grid: torch.Tensor) -> None:
    if grid.dim() != 1 or grid.shape[0] < 3:
        raise ValueError(f"grid: expected a 1-d tensor of at least 3 points, got shape {tuple(grid.shape)}")
    steps = grid.diff()
    if not bool((steps > 0).all()) or not torch.allclose(steps, steps[0].expand_as(steps), rtol=1e-6):
        raise ValueError("grid: expected equally spaced, increasing points")
