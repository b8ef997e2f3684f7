"""Filters that do not stay lost: a robust transition and a defensive mixture proposal.

A particle filter whose cloud has lost the target cannot find it again by itself: every
particle it proposes sits near the lost cloud, and a particle placed near the target by
any other means gets the weight ``p(x_t | x_{t-1})`` of a jump the model says is
impossible. Recovery needs two principled pieces, used together:

- :class:`RobustTransition`: the model the filter targets admits, with a small
  probability ``jump``, that the state is re-drawn from a broad ``birth`` density:
  ``p_r(x_t | x_{t-1}) = (1 - jump) p(x_t | x_{t-1}) + jump b(x_t)``. This is a change
  of the model, so the filter's likelihood estimate is that of the robust model: it can
  never fall below ``log(1 - jump)`` per step under the original model's estimate (about
  ``-jump`` nats a step, ``-0.01`` for ``jump = 0.01``), and it stays finite where the
  original model's evidence would be ``-inf`` for a lost filter.
- :class:`MixtureProposal`: each particle is drawn from the main proposal with
  probability ``1 - fraction`` and from a ``defensive`` proposal (broad, or driven by the
  observation) with probability ``fraction``, independently; its weight uses the
  mixture's density ``(1 - fraction) q(x) + fraction q_d(x)`` (defensive importance
  sampling), so the weights stay exact importance weights and the likelihood estimate
  stays unbiased for the robust model.

:class:`TransitionProposal` lets the dynamics themselves be the main component (a
bootstrap filter with a defensive share), and :class:`IndependentGaussian` is a broad
state-independent density (a birth density, or a defensive proposal).

>>> from oldpf_td.modules.linear_gaussian import random_walk_dynamics, identity_measurement
>>> from oldpf_td.modules.filter import build_filter
>>> from oldpf_td.modules.priors import GaussianPrior
>>> dynamics = random_walk_dynamics(2)
>>> broad = IndependentGaussian(torch.zeros(2), torch.full((2,), 10.0))
>>> pf = build_filter(
...     dynamics=RobustTransition(dynamics, broad, jump=0.01),
...     proposal=MixtureProposal(TransitionProposal(dynamics), broad, fraction=0.1),
...     measurement=identity_measurement(2),
...     prior=GaussianPrior(torch.zeros(2), torch.eye(2)), num_particles=50)
>>> from tensordict import TensorDict
>>> outputs, _ = pf.filter(TensorDict({"observation": torch.randn(3, 7, 2)}, [3, 7]))
>>> outputs["estimate"].shape
torch.Size([3, 7, 2])
"""

from __future__ import annotations

import math

import torch
from torch import nn

from oldpf_td.modules.maps import check_last_dim
from oldpf_td.modules.noise import standard_normal_log_prob

__all__ = ["IndependentGaussian", "MixtureProposal", "RobustTransition", "TransitionProposal", "defend"]


def _check_probability(name: str, value: float) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 < value < 1.0:
        raise ValueError(f"{name}: expected a probability strictly between 0 and 1, got {value!r}")
    return float(value)


class IndependentGaussian(nn.Module):
    """A fixed diagonal Gaussian ``N(mean, diag(scale**2))`` over the state, ignoring the past.

    It serves as a birth density of :class:`RobustTransition` (``log_prob(x)``) and as a
    broad defensive proposal of :class:`MixtureProposal` (``sample(x_prev, y)``,
    ``log_prob(x, x_prev, y)``), and as a prior (``sample(B, N)`` through :meth:`draw`).

    Args:
        mean: ``(d_x,)``.
        scale: ``(d_x,)``, positive.

    >>> g = IndependentGaussian(torch.zeros(2), torch.ones(2))
    >>> round(g.log_prob(torch.zeros(1, 2)).item(), 4)
    -1.8379
    """

    def __init__(self, mean: torch.Tensor, scale: torch.Tensor) -> None:
        super().__init__()
        if mean.dim() != 1 or mean.shape != scale.shape:
            raise ValueError(
                f"mean {tuple(mean.shape)} and scale {tuple(scale.shape)}: expected equal shapes (d_x,)"
            )
        if not bool((scale > 0).all()) or not bool(torch.isfinite(mean).all()):
            raise ValueError(f"scale must be positive and mean finite, got mean {mean} and scale {scale}")
        self.state_dim = mean.shape[0]
        self.register_buffer("mean", mean.clone())
        self.register_buffer("scale", scale.clone())

    def draw(self, like: torch.Tensor) -> torch.Tensor:
        """A draw of the shape of ``like`` ``(..., d_x)``."""
        return self.mean + self.scale * torch.randn_like(like)

    def sample(
        self, x_prev: torch.Tensor, y: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """One draw per row of ``x_prev`` ``(..., d_x)`` and its log-density (the past is ignored)."""
        check_last_dim(x_prev, self.state_dim, "previous state")
        x = self.draw(x_prev)
        return x, self.log_prob(x)

    def log_prob(self, x: torch.Tensor, x_prev: torch.Tensor | None = None, y: torch.Tensor | None = None):
        """``log N(x; mean, diag(scale**2))`` summed over the last dimension."""
        check_last_dim(x, self.state_dim, "state")
        return standard_normal_log_prob((x - self.mean) / self.scale) - self.scale.log().sum()


class RobustTransition(nn.Module):
    """``p_r(x_t | x_{t-1}) = (1 - jump) p(x_t | x_{t-1}) + jump b(x_t)``.

    The dynamic model a filter should target when it must be able to re-acquire a state it
    has lost (see the module docstring for what it changes in the likelihood estimate).

    Args:
        dynamics: the dynamic model (``sample``, ``log_prob``).
        birth: a broad density with ``log_prob(x)`` and ``draw(like)``
            (e.g. :class:`IndependentGaussian`).
        jump: the probability ``0 < jump < 1`` of a re-draw from ``birth`` at each step.
        density: a :class:`TransitionProposal` of ``dynamics`` whose ``log_prob(x, x_prev, None)``
            stands for the dynamics' (it hands back the value it computed for the mixture
            proposal; ``None``: ``dynamics.log_prob``). :func:`defend` passes it.

    >>> from oldpf_td.modules.linear_gaussian import random_walk_dynamics
    >>> birth = IndependentGaussian(torch.zeros(2), 10 * torch.ones(2))
    >>> r = RobustTransition(random_walk_dynamics(2), birth, 0.01)
    >>> far = torch.full((1, 1, 2), 50.0)
    >>> bool(r.log_prob(far, torch.zeros(1, 1, 2)) > -40.0)  # the jump keeps a far move possible
    True
    """

    def __init__(
        self, dynamics: nn.Module, birth: nn.Module, jump: float, density: nn.Module | None = None
    ) -> None:
        super().__init__()
        self.dynamics = dynamics
        self.birth = birth
        self.jump = _check_probability("jump", jump)
        self.state_dim = int(dynamics.state_dim)
        # Where the dynamics' density comes from: a TransitionProposal of the same dynamics
        # (see :func:`defend`) hands back the value it computed for the mixture proposal.
        self._density = (density,) if density is not None else None

    def sample(self, x_prev: torch.Tensor) -> torch.Tensor:
        """``x_t`` from the mixture: a birth draw with probability ``jump`` per particle."""
        x = self.dynamics.sample(x_prev)
        born = torch.rand(x.shape[:-1], device=x.device) < self.jump
        return torch.where(born.unsqueeze(-1), self.birth.draw(x), x)

    def log_prob(self, x: torch.Tensor, x_prev: torch.Tensor) -> torch.Tensor:
        """``log p_r(x | x_prev)`` in log space (a logaddexp of the two terms)."""
        if self._density is None:
            log_p = self.dynamics.log_prob(x, x_prev)
        else:
            log_p = self._density[0].log_prob(x, x_prev, None)
        return torch.logaddexp(math.log1p(-self.jump) + log_p, math.log(self.jump) + self.birth.log_prob(x))

    def extra_repr(self) -> str:
        return f"jump={self.jump}"


class TransitionProposal(nn.Module):
    """The dynamics as a proposal: ``q(x_t | x_{t-1}, y_t) = p(x_t | x_{t-1})``.

    The main component of a bootstrap filter with a defensive share. The dynamics are held
    by reference, not registered, so their parameters belong to the filter's dynamics only
    (freezing the proposal does not freeze them).

    >>> from oldpf_td.modules.linear_gaussian import random_walk_dynamics
    >>> q = TransitionProposal(random_walk_dynamics(2))
    >>> x, log_q = q.sample(torch.zeros(3, 4, 2), torch.zeros(3, 2))
    >>> torch.allclose(log_q, q.log_prob(x, torch.zeros(3, 4, 2), torch.zeros(3, 2)))
    True
    """

    def __init__(self, dynamics: nn.Module) -> None:
        super().__init__()
        self._dynamics = (dynamics,)
        self.state_dim = int(dynamics.state_dim)
        self._last: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None

    @property
    def dynamics(self) -> nn.Module:
        return self._dynamics[0]

    def sample(self, x_prev: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        sample_with_log_prob = getattr(self.dynamics, "sample_with_log_prob", None)
        if sample_with_log_prob is not None:
            return sample_with_log_prob(x_prev)
        x = self.dynamics.sample(x_prev)
        return x, self.dynamics.log_prob(x, x_prev)

    def log_prob(self, x: torch.Tensor, x_prev: torch.Tensor, y: torch.Tensor | None) -> torch.Tensor:
        """``log p(x | x_prev)``; asked again for the very same tensors (the filter step's
        transition density after the mixture's), it returns the value it computed."""
        last = self._last
        if last is not None and last[0] is x and last[1] is x_prev:
            return last[2]
        log_p = self.dynamics.log_prob(x, x_prev)
        self._last = (x, x_prev, log_p)
        return log_p


class MixtureProposal(nn.Module):
    """A defensive mixture ``(1 - fraction) q(x | x_prev, y) + fraction q_d(x | x_prev, y)``.

    Each particle draws its component independently (probability ``fraction`` of the
    defensive one), and its ``log q`` is the mixture's density at the drawn value, so the
    filter's weights are exact importance weights. Both components need ``sample(x_prev,
    y) -> (x, log_q)`` and ``log_prob(x, x_prev, y)``. The discrete component choice does
    not depend on any parameter; the drawn values stay reparameterised.

    Args:
        main: the proposal used most of the time (a learned proposal, or
            :class:`TransitionProposal`).
        defensive: a broad or observation-driven proposal (e.g. :class:`IndependentGaussian`
            or :class:`~oldpf_td.experiments.tasks.tracking.models.SensorInversionProposal`).
        fraction: the defensive share ``0 < fraction < 1``.
    """

    def __init__(self, main: nn.Module, defensive: nn.Module, fraction: float) -> None:
        super().__init__()
        self.main = main
        self.defensive = defensive
        self.fraction = _check_probability("fraction", fraction)
        self.state_dim = int(main.state_dim)
        self.obs_dim = getattr(main, "obs_dim", None)

    def sample(self, x_prev: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Draw one particle per row of ``x_prev`` and its mixture log-density."""
        x_main, log_main_at_main = self.main.sample(x_prev, y)
        x_def, log_def_at_def = self.defensive.sample(x_prev, y)
        chosen = torch.rand(x_main.shape[:-1], device=x_main.device) < self.fraction
        x = torch.where(chosen.unsqueeze(-1), x_def, x_main)
        # Each component's density at the other's draws; its own draws keep the value it returned.
        log_main = torch.where(chosen, self.main.log_prob(x, x_prev, y), log_main_at_main)
        log_def = torch.where(chosen, log_def_at_def, self.defensive.log_prob(x, x_prev, y))
        return x, self._mix(log_main, log_def)

    def log_prob(self, x: torch.Tensor, x_prev: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """The mixture's ``log q(x | x_prev, y)``."""
        return self._mix(self.main.log_prob(x, x_prev, y), self.defensive.log_prob(x, x_prev, y))

    def _mix(self, log_main: torch.Tensor, log_def: torch.Tensor) -> torch.Tensor:
        return torch.logaddexp(math.log1p(-self.fraction) + log_main, math.log(self.fraction) + log_def)

    def extra_repr(self) -> str:
        return f"fraction={self.fraction}"


def defend(
    dynamics: nn.Module,
    proposal: nn.Module | None,
    defensive: nn.Module,
    birth: nn.Module,
    fraction: float = 0.1,
    jump: float = 0.01,
) -> tuple[RobustTransition, MixtureProposal]:
    """The ``(dynamics, proposal)`` pair of a filter that can re-acquire a lost state.

    ``proposal=None`` (a bootstrap filter) makes the dynamics the main component. Pass the
    result to :func:`~oldpf_td.modules.filter.build_filter` (or ``nf_dpf``) as its dynamics and
    proposal.

    Args:
        dynamics: the dynamic model (``sample``, ``log_prob``).
        proposal: the main proposal, or ``None`` (the dynamics proposes).
        defensive: the defensive proposal mixed in (``sample(x_prev, y)``, ``log_prob``).
        birth: the broad density of the dynamics' jump (see :class:`RobustTransition`).
        fraction: the defensive proposal's share of the particles (see :class:`MixtureProposal`).
        jump: the jump probability of :class:`RobustTransition`.

    >>> from oldpf_td.modules.linear_gaussian import random_walk_dynamics
    >>> broad = IndependentGaussian(torch.zeros(2), torch.full((2,), 10.0))
    >>> dynamics, proposal = defend(random_walk_dynamics(2), None, broad, broad)
    >>> type(dynamics).__name__, type(proposal.main).__name__
    ('RobustTransition', 'TransitionProposal')
    """
    if proposal is None:
        main = TransitionProposal(dynamics)
        robust = RobustTransition(dynamics, birth, jump, density=main)
        return robust, MixtureProposal(main, defensive, fraction)
    return RobustTransition(dynamics, birth, jump), MixtureProposal(proposal, defensive, fraction)
