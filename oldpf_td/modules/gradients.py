"""How a filter's log-evidence is differentiated through resampling: a mode, set by a context.

The filter's forward values never change; only the gradient of the log-evidence estimate
does. Three estimators:

- ``values`` (the default, the paper's): gradients flow through the reparameterised particle
  values, also across resampling, never through the ancestor draws. Biased: it misses how the
  ancestors depend on the weights (for parameters of the dynamics, badly: see
  ``docs/results/report.md``).
- ``stop_gradient`` (Scibior and Wood, 2021): particle values are constants (no pathwise
  gradient), every weight is ``p_theta(x_t | x_{t-1}) g_theta(y_t | x_t) / stop_grad(q(x_t))``,
  and each resampled particle carries its ancestor's factor ``w_a / stop_grad(w_a)`` (value 1,
  gradient that of ``log w_a``). Autograd of the log-evidence then gives the Fisher identity's
  estimate ``sum_i W_T^i grad log p_theta(x^i_{0:T}, y_{1:T})`` over the surviving paths:
  consistent, with a variance that grows with the window length (path degeneracy).
- ``marginal`` (Poyiadjis, Doucet and Singh, 2011): the same, but each weight uses the mixture
  over the previous weighted cloud, ``g(y_t | x_t^i) sum_j W_{t-1}^j p(x_t^i | x_{t-1}^j) /
  stop_grad(sum_j W_{t-1}^j q(x_t^i | x_{t-1}^j))``, with ``W_{t-1}^j`` carrying their own
  gradient: O(N^2) per step, a variance that grows more slowly with the window length.

With ``stop_gradient`` and ``marginal`` the proposal gets no gradient: the likelihood does not
depend on it. Across windows the carried particles are detached (values and weights), so the
gradient is that of the window's log-evidence given the carried cloud: a truncation that ignores
how the parameters moved the cloud before the window (as truncated back-propagation does).

A fourth estimator, ``recursive`` (:class:`~oldpf_td.objectives.OnlineELBOLoss`'s
``resampling_gradient``; the filter runs in the ``marginal`` mode), removes the truncation: the
carried particles keep ``d log W / d theta`` per particle and give it back to their log-weights
as a gradient at the next window's start, so the windows' gradients add up to the O(N^2)
estimate of the score of the whole history (recursive maximum likelihood; see
:mod:`oldpf_td.modules.recursive_score`).

A fifth, ``paris`` (Olsson and Westerborn, 2017), estimates the same score by online smoothing:
the filter runs in the ``paris`` mode (particle values are constants, as in ``stop_gradient``)
and a step module carries, per particle, a statistic whose gradient is the smoothed score given
that particle, updated from ``K`` draws of the backward kernel (see
:mod:`oldpf_td.modules.paris`).

>>> with resampling_gradient_mode("stop_gradient"):
...     current_mode()
'stop_gradient'
>>> current_mode()
'values'
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from contextvars import ContextVar

import torch
from tensordict import TensorDictBase
from torch.utils.checkpoint import checkpoint

__all__ = [
    "CLOUD_DIAGONAL",
    "CLOUD_KEEPING_MODES",
    "CLOUD_LOG_WEIGHT",
    "CLOUD_PARIS_STATISTIC",
    "CLOUD_X",
    "FILTER_MODES",
    "PARIS_STATISTIC",
    "current_mode",
    "detaches_values",
    "marginal_log_density",
    "pairwise_log_density",
    "resampling_gradient_mode",
]

#: The modes the filter itself implements (``score`` is a term the loss adds; see
#: :class:`~oldpf_td.objectives.OnlineELBOLoss`).
FILTER_MODES = ("values", "stop_gradient", "marginal", "paris")

_MODE: ContextVar[str] = ContextVar("resampling_gradient", default="values")


@contextlib.contextmanager
def resampling_gradient_mode(mode: str) -> Iterator[None]:
    """Within the block every filter step differentiates its resampling as ``mode`` says.

    Args:
        mode: one of :data:`FILTER_MODES` (see the module docstring).
    """
    if mode not in FILTER_MODES:
        raise ValueError(f"unknown resampling gradient mode {mode!r}; known: {list(FILTER_MODES)}")
    token = _MODE.set(mode)
    try:
        yield
    finally:
        _MODE.reset(token)


def current_mode() -> str:
    """The mode in force (``values`` outside any :func:`resampling_gradient_mode` block)."""
    return _MODE.get()


def detaches_values() -> bool:
    """Whether particle values are constants for the gradient (``stop_gradient``, ``marginal``)."""
    return _MODE.get() != "values"


#: Leaves of the particle state that the ``marginal`` mode adds: the weighted cloud before the
#: last resampling (its values, its normalised log-weights with their gradient) and, per
#: particle, whether the row kept its particles (no resampling: each particle is its own
#: ancestor and its weight carries the gradient instead).
CLOUD_X, CLOUD_LOG_WEIGHT, CLOUD_DIAGONAL = "cloud_x", "cloud_log_weight", "cloud_diagonal"
#: The ``paris`` mode's per-particle statistic (its gradient is the particle's smoothed score;
#: see :mod:`oldpf_td.modules.paris`) and the same of the cloud before the last resampling,
#: which the ``paris`` mode keeps beside :data:`CLOUD_X` and :data:`CLOUD_LOG_WEIGHT`.
PARIS_STATISTIC, CLOUD_PARIS_STATISTIC = "paris_statistic", "cloud_paris_statistic"
#: The modes that keep the cloud before resampling in the particle state.
CLOUD_KEEPING_MODES = ("marginal", "paris")


def marginal_log_density(
    log_prob, x: torch.Tensor, particles: TensorDictBase, pairwise_log_prob=None
) -> torch.Tensor:
    """``log sum_j W_j k(x_i | x_j)`` for each new particle ``x_i`` ``(B, N, d)``: ``(B, N)``.

    ``log_prob(x, x_prev)`` is the kernel ``k`` (shapes ``(B, M, d)`` each); the cloud is
    the particle state's ``cloud_*`` leaves (see :data:`CLOUD_X`). Without them (particles
    from the prior, or carried from a run in another mode) and in rows marked
    ``cloud_diagonal``, each particle's own ancestor is used: ``k(x_i | x_i^prev)``.
    ``pairwise_log_prob(x, x_prev)``, when the kernel has one (``(B, N, d)`` and ``(B, M, d)``
    to ``(B, N, M)`` with ``out[b, i, j] = k(x[b, i] | x_prev[b, j])``: the new particles on the
    middle axis, the previous ones on the last, as
    :meth:`~oldpf_td.modules.dynamics.FlowDynamics.pairwise_log_prob`), computes all pairs at
    once; otherwise ``log_prob`` runs on the ``N M`` expanded pairs.

    >>> from tensordict import TensorDict
    >>> kernel = lambda x, x_prev: -0.5 * ((x - x_prev) ** 2).sum(-1)
    >>> cloud = TensorDict({"x": torch.zeros(1, 2, 1), CLOUD_X: torch.tensor([[[0.0], [2.0]]]),
    ...     CLOUD_LOG_WEIGHT: torch.log(torch.tensor([[0.5, 0.5]])),
    ...     CLOUD_DIAGONAL: torch.zeros(1, 2, dtype=torch.bool)}, [1, 2])
    >>> marginal_log_density(kernel, torch.tensor([[[1.0], [1.0]]]), cloud).exp().tolist()
    [[0.6065306663513184, 0.6065306663513184]]
    """
    if CLOUD_X not in particles.keys():
        return log_prob(x, particles.get("x"))
    prev_x, prev_log_weight = particles.get(CLOUD_X), particles.get(CLOUD_LOG_WEIGHT)
    if torch.is_grad_enabled():
        # The N x M pairs are recomputed in the backward pass instead of kept in the graph:
        # memory O(N d) a step instead of O(N M d), for about one more forward pass.
        mixture = checkpoint(
            _mixture, log_prob, pairwise_log_prob, x, prev_x, prev_log_weight, use_reentrant=False
        )
    else:
        mixture = _mixture(log_prob, pairwise_log_prob, x, prev_x, prev_log_weight)
    own = log_prob(x, particles.get("x")) if x.shape[1] == prev_x.shape[1] else mixture
    diagonal = particles.get(CLOUD_DIAGONAL)
    return torch.where(diagonal, own, mixture)


def _mixture(
    log_prob, pairwise_log_prob, x: torch.Tensor, prev_x: torch.Tensor, prev_log_weight: torch.Tensor
) -> torch.Tensor:
    """``log sum_j exp(prev_log_weight_j) k(x_i | prev_x_j)`` over all N x M pairs: ``(B, N)``."""
    pairs = pairwise_log_density(log_prob, pairwise_log_prob, x, prev_x)
    return torch.logsumexp(pairs + prev_log_weight.unsqueeze(1), -1)


def pairwise_log_density(log_prob, pairwise_log_prob, x: torch.Tensor, prev_x: torch.Tensor) -> torch.Tensor:
    """``out[b, i, j] = log k(x[b, i] | prev_x[b, j])`` ``(B, N, M)`` for ``x`` ``(B, N, d)`` and
    ``prev_x`` ``(B, M, d)``: by ``pairwise_log_prob(x, prev_x)`` where given (not ``None``),
    else ``log_prob`` on the ``N M`` expanded pairs.

    >>> kernel = lambda x, x_prev: -0.5 * ((x - x_prev) ** 2).sum(-1)
    >>> pairwise_log_density(kernel, None, torch.tensor([[[0.0], [3.0]]]), torch.tensor([[[1.0]]])).tolist()
    [[[-0.5], [-2.0]]]
    """
    if pairwise_log_prob is not None:
        return pairwise_log_prob(x, prev_x)
    batch, n, d = x.shape
    m = prev_x.shape[1]
    return log_prob(
        x.unsqueeze(2).expand(batch, n, m, d).reshape(batch, n * m, d),
        prev_x.unsqueeze(1).expand(batch, n, m, d).reshape(batch, n * m, d),
    ).reshape(batch, n, m)
