"""Dynamic models ``p(x_t | x_{t-1})``.

A dynamic model offers ``sample(x_prev) -> x`` (reparameterised) and
``log_prob(x, x_prev)``. :class:`FlowDynamics` is the NF-DPF dynamic model:
a Gaussian base ``g`` around a mean map, pushed through a normalising flow
``T``; the density of a particle is evaluated by inverting ``T`` (change of
variables), so the flow really shapes the model.
"""

from __future__ import annotations

import torch
from torch import nn

from oldpf_td.modules.flows import Flow
from oldpf_td.modules.maps import check_last_dim

__all__ = ["FlowDynamics", "TranslationInvariantDynamics"]


class FlowDynamics(nn.Module):
    """``x_t = T(x_dot)``, ``x_dot ~ g = mean_map(x_{t-1}) + noise``.

    Args:
        state_dim: ``d_x``.
        mean_map: the base mean, a map ``(..., d_x) -> (..., d_x)``.
        noise: the base noise (``DiagonalGaussianNoise`` or ``FullGaussianNoise``).
        flow: the flow ``T``; ``None`` makes a Gaussian dynamic model.

    >>> from oldpf_td.modules.maps import LinearMap
    >>> from oldpf_td.modules.noise import DiagonalGaussianNoise
    >>> from oldpf_td.modules.flows import realnvp
    >>> dyn = FlowDynamics(2, LinearMap(2, 2), DiagonalGaussianNoise(2), realnvp(2))
    >>> x_prev = torch.zeros(1, 5, 2)
    >>> dyn.log_prob(dyn.sample(x_prev), x_prev).shape
    torch.Size([1, 5])
    """

    def __init__(
        self, state_dim: int, mean_map: nn.Module, noise: nn.Module, flow: Flow | None = None
    ) -> None:
        super().__init__()
        self.state_dim = state_dim
        self.mean_map = mean_map
        self.noise = noise
        self.flow = flow

    def sample(self, x_prev: torch.Tensor) -> torch.Tensor:
        """Draw ``x_t`` for each particle ``x_prev`` (gradients flow through)."""
        check_last_dim(x_prev, self.state_dim, "previous state")
        mean = self.mean_map(x_prev)
        base = mean + self.noise.sample(mean)
        if self.flow is None:
            return base
        return self.flow(base)[0]

    def sample_with_log_prob(self, x_prev: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Draw ``x_t`` and return its log-density, without inverting the flow."""
        check_last_dim(x_prev, self.state_dim, "previous state")
        mean = self.mean_map(x_prev)
        sample_with_log_prob = getattr(self.noise, "sample_with_log_prob", None)
        if sample_with_log_prob is not None:
            residual, log_prob = sample_with_log_prob(mean)
        else:
            residual = self.noise.sample(mean)
            log_prob = self.noise.log_prob(residual)
        base = mean + residual
        if self.flow is None:
            return base, log_prob
        x, log_det = self.flow(base)
        return x, log_prob - log_det

    def pairwise_log_prob(self, x: torch.Tensor, x_prev: torch.Tensor) -> torch.Tensor:
        """``log p(x_i | x_prev_j)`` for every pair: ``(B, N, d)`` and ``(B, M, d)`` give ``(B, N, M)``.

        ``out[b, i, j] = log p(x[b, i] | x_prev[b, j])``: the new particles on the middle axis,
        the previous ones on the last (the orientation the ``marginal`` gradient checks).

        ``T^{-1}`` does not depend on ``x_prev``: the flow runs on the ``N`` particles and the mean
        on the ``M`` previous ones, and only the Gaussian base density is evaluated per pair
        (one matrix product), for the ``marginal`` resampling gradient's mixture.

        >>> from oldpf_td.modules.maps import LinearMap
        >>> from oldpf_td.modules.noise import DiagonalGaussianNoise
        >>> from oldpf_td.modules.flows import realnvp
        >>> dyn = FlowDynamics(2, LinearMap(2, 2), DiagonalGaussianNoise(2), realnvp(2, identity_init=False))
        >>> x, x_prev = torch.randn(1, 3, 2), torch.randn(1, 4, 2)
        >>> direct = dyn.log_prob(x[:, 1:2].expand(1, 4, 2), x_prev)
        >>> torch.allclose(dyn.pairwise_log_prob(x, x_prev)[:, 1], direct, atol=1e-5)
        True
        """
        check_last_dim(x, self.state_dim, "state")
        if self.flow is None:
            return self.noise.pairwise_log_prob(x, self.mean_map(x_prev))
        base, log_det_inverse = self.flow.inverse(x)
        return self.noise.pairwise_log_prob(base, self.mean_map(x_prev)) + log_det_inverse.unsqueeze(-1)

    def log_prob(self, x: torch.Tensor, x_prev: torch.Tensor) -> torch.Tensor:
        """``log p(x | x_prev)`` by change of variables through ``T^{-1}``."""
        check_last_dim(x, self.state_dim, "state")
        if self.flow is None:
            return self.noise.log_prob(x - self.mean_map(x_prev))
        base, log_det_inverse = self.flow.inverse(x)
        return self.noise.log_prob(base - self.mean_map(x_prev)) + log_det_inverse

    def max_log_prob(self, x: torch.Tensor) -> torch.Tensor:
        """``sup over x_prev of log p(x | x_prev)`` ``(B, N)`` for ``x`` ``(B, N, d)``: the base noise's
        log-density at a zero residual (its maximum: the noise is a zero-mean Gaussian), plus the
        flow's ``log |det d T^{-1} / dx|`` at ``x``. The bound of the ``paris`` gradient's
        accept-reject backward draws (:mod:`oldpf_td.modules.paris`).

        >>> from oldpf_td.modules.maps import LinearMap
        >>> from oldpf_td.modules.noise import DiagonalGaussianNoise
        >>> dyn = FlowDynamics(2, LinearMap(2, 2), DiagonalGaussianNoise(2))
        >>> x, x_prev = torch.randn(1, 3, 2), torch.randn(1, 3, 2)
        >>> bool((dyn.log_prob(x, x_prev) <= dyn.max_log_prob(x)).all())
        True
        """
        check_last_dim(x, self.state_dim, "state")
        if self.flow is None:
            return self.noise.log_prob(torch.zeros_like(x))
        base, log_det_inverse = self.flow.inverse(x)
        return self.noise.log_prob(torch.zeros_like(base)) + log_det_inverse


class TranslationInvariantDynamics(nn.Module):
    """A dynamic model that does not depend on where the state is: the first ``position_dims``
    coordinates are positions, which the inner model never sees.

    ``x_t = s(x_{t-1}) + r_t`` with ``r_t ~ inner(. | z_{t-1})``, where ``z`` is the state with
    its positions set to 0 and ``s(x) = (positions of x, 0, ..., 0)``: the inner model draws
    the position increment and the other coordinates (velocities, turn rate) from what it sees
    of the previous state without its position. A target's motion law is the same wherever the
    target is, so a model pre-trained in one region of space applies in another (the
    maneuvering-target task's online circle lies where no pre-training trajectory went). The
    shift by ``s`` has a unit Jacobian: ``log p(x_t | x_{t-1}) = log inner(x_t - s(x_{t-1}) | z_{t-1})``.

    At the start (an inner model whose mean is the identity) the position stays where it was.

    Args:
        inner: the dynamic model of the relative state (``sample``, ``log_prob``; optionally
            ``sample_with_log_prob``), e.g. a :class:`FlowDynamics`.
        position_dims: how many leading coordinates are positions.

    >>> from oldpf_td.modules.maps import LinearMap
    >>> from oldpf_td.modules.noise import DiagonalGaussianNoise
    >>> dyn = TranslationInvariantDynamics(FlowDynamics(3, LinearMap(3, 3), DiagonalGaussianNoise(3)), 2)
    >>> x_prev = torch.tensor([[[1.0, 2.0, 0.5]]])
    >>> x = torch.tensor([[[1.5, 2.0, 0.4]]])
    >>> moved = x_prev + torch.tensor([100.0, -50.0, 0.0])   # the same state elsewhere
    >>> bool(torch.allclose(dyn.log_prob(x, x_prev), dyn.log_prob(x + moved - x_prev, moved)))
    True
    """

    def __init__(self, inner: nn.Module, position_dims: int) -> None:
        super().__init__()
        self.state_dim = int(inner.state_dim)
        if not 0 < position_dims < self.state_dim:
            raise ValueError(
                f"position_dims must lie in [1, {self.state_dim - 1}] for a {self.state_dim}-d state, "
                f"got {position_dims!r}"
            )
        self.inner = inner
        self.position_dims = int(position_dims)

    def _split(self, x_prev: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(z, s)``: the previous state without its positions, and the positions' shift."""
        check_last_dim(x_prev, self.state_dim, "previous state")
        k = self.position_dims
        rest = x_prev[..., k:]
        z = torch.cat([torch.zeros_like(x_prev[..., :k]), rest], -1)
        shift = torch.cat([x_prev[..., :k], torch.zeros_like(rest)], -1)
        return z, shift

    def sample(self, x_prev: torch.Tensor) -> torch.Tensor:
        """Draw ``x_t`` for each particle ``x_prev`` (gradients flow through)."""
        z, shift = self._split(x_prev)
        return shift + self.inner.sample(z)

    def sample_with_log_prob(self, x_prev: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Draw ``x_t`` and return its log-density."""
        z, shift = self._split(x_prev)
        joint = getattr(self.inner, "sample_with_log_prob", None)
        if joint is None:
            relative = self.inner.sample(z)
            return shift + relative, self.inner.log_prob(relative, z)
        relative, log_prob = joint(z)
        return shift + relative, log_prob

    def log_prob(self, x: torch.Tensor, x_prev: torch.Tensor) -> torch.Tensor:
        """``log p(x | x_prev)``: the inner density of ``x`` relative to ``x_prev``'s position."""
        check_last_dim(x, self.state_dim, "state")
        z, shift = self._split(x_prev)
        return self.inner.log_prob(x - shift, z)

    def pairwise_log_prob(self, x: torch.Tensor, x_prev: torch.Tensor) -> torch.Tensor:
        """``log p(x_i | x_prev_j)`` for every pair: ``(B, N, d)`` and ``(B, M, d)`` give ``(B, N, M)``
        (row ``i`` is the particle ``x_i``, column ``j`` the previous particle ``x_prev_j``).

        Each pair has its own relative state, so the inner density runs on all ``N * M`` pairs.

        >>> from oldpf_td.modules.maps import LinearMap
        >>> from oldpf_td.modules.noise import DiagonalGaussianNoise
        >>> dyn = TranslationInvariantDynamics(FlowDynamics(3, LinearMap(3, 3), DiagonalGaussianNoise(3)), 1)
        >>> x, x_prev = torch.randn(1, 3, 3), torch.randn(1, 4, 3)
        >>> direct = dyn.log_prob(x[:, 1:2].expand(1, 4, 3), x_prev)
        >>> torch.allclose(dyn.pairwise_log_prob(x, x_prev)[:, 1], direct, atol=1e-5)
        True
        """
        check_last_dim(x, self.state_dim, "state")
        n, m = x.shape[-2], x_prev.shape[-2]
        pairs_x = x.unsqueeze(-2).expand(*x.shape[:-1], m, self.state_dim)
        pairs_prev = x_prev.unsqueeze(-3).expand(*x_prev.shape[:-2], n, m, self.state_dim)
        batch = x.shape[:-2]
        flat = self.log_prob(
            pairs_x.reshape(*batch, n * m, self.state_dim), pairs_prev.reshape(*batch, n * m, self.state_dim)
        )
        return flat.reshape(*batch, n, m)
