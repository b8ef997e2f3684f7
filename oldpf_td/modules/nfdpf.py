"""A ready-made normalising-flow differentiable particle filter (NF-DPF).

:func:`nf_dpf` builds the paper's three learned components from the library's
parts and composes them into a :class:`~oldpf_td.modules.filter.ParticleFilter`:

- dynamics: ``x_t = T(x_dot)``, ``x_dot ~ N(x_{t-1} + MLP(x_{t-1}), diag(s_g**2))``;
- proposal: ``x_t = F(x_hat; e(y_t))``, ``x_hat ~ N(x_{t-1} + MLP([x_{t-1}, e(y_t)]), diag(s_h**2))``;
- measurement: ``y_t = G(z; x_t)``, ``z ~ N(0, I)``, with ``G`` a linear mean map plus
  a conditional flow: an elementwise affine block whose scale and shift are an
  MLP of the state (the nonlinear mean), then RealNVP couplings.

Every network acts in normalised coordinates (fixed ``state_normaliser`` and
``obs_normaliser``), and any component can be replaced by a known or
partly-known model through the ``dynamics``, ``proposal`` and ``measurement``
arguments.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from oldpf_td.modules.defensive import defend
from oldpf_td.modules.dynamics import FlowDynamics
from oldpf_td.modules.filter import ParticleFilter, build_filter
from oldpf_td.modules.flows import ConditionalElementwiseAffine, Flow, NormalisedFlow, realnvp
from oldpf_td.modules.maps import FixedAffine, LinearMap, Normalised, ResidualMLP
from oldpf_td.modules.measurement import FlowMeasurement
from oldpf_td.modules.noise import DiagonalGaussianNoise
from oldpf_td.modules.proposals import FlowProposal
from oldpf_td.modules.resampling import DEFAULT_ESS_THRESHOLD, Resampler

__all__ = ["flow_dynamics", "flow_measurement", "flow_proposal", "nf_dpf"]


#: Learned means are soft-bounded to this many normalised units (see ``Normalised``).
MEAN_BOUND = 20.0


def _normalised(inner: nn.Module, normaliser: FixedAffine | None) -> nn.Module:
    return inner if normaliser is None else Normalised(inner, normaliser, bound=MEAN_BOUND)


def _normalised_flow(flow: Flow, normaliser: FixedAffine | None) -> nn.Module:
    return flow if normaliser is None else NormalisedFlow(flow, normaliser)


def flow_dynamics(
    state_dim: int,
    hidden: Sequence[int] = (32,),
    num_blocks: int = 2,
    scale: float | torch.Tensor = 1.0,
    state_normaliser: FixedAffine | None = None,
    ensemble_size: int | None = None,
    linear_weight: torch.Tensor | None = None,
) -> FlowDynamics:
    """The learned dynamic model (base Gaussian around a residual MLP, flow ``T``).

    ``linear_weight`` starts the mean network's linear part (in normalised units, shape
    ``(d_x, d_x)``); by default the identity. Far outside the training states the MLP's tanh
    units saturate and the linear part alone sets how fast the mean pulls a state back.

    Args:
        state_dim: ``d_x``.
        hidden: the hidden widths of the mean network and of the flow's couplings.
        num_blocks: the flow's coupling blocks.
        scale: the base Gaussian's initial standard deviation (a float or ``(d_x,)``).
        state_normaliser: the affine map into normalised state units (``None``: none).
        ensemble_size: independent parameter copies ``E`` (``None``: one).
        linear_weight: the mean network's starting linear part (``None``: the identity).

    >>> flow_dynamics(3).sample(torch.zeros(2, 5, 3)).shape
    torch.Size([2, 5, 3])
    >>> still = flow_dynamics(3, linear_weight=torch.zeros(3, 3))
    >>> still.mean_map(torch.full((1, 3), 7.0)).tolist()
    [[0.0, 0.0, 0.0]]
    """
    mean = _normalised(
        ResidualMLP(state_dim, state_dim, hidden, linear_weight, ensemble_size=ensemble_size),
        state_normaliser,
    )
    flow = _normalised_flow(
        realnvp(state_dim, 0, num_blocks, hidden, ensemble_size=ensemble_size), state_normaliser
    )
    noise = DiagonalGaussianNoise(state_dim, scale, ensemble_size=ensemble_size, parameterisation="bounded")
    return FlowDynamics(state_dim, mean, noise, flow)


def flow_proposal(
    state_dim: int,
    obs_dim: int,
    hidden: Sequence[int] = (32,),
    num_blocks: int = 2,
    scale: float | torch.Tensor = 1.0,
    state_normaliser: FixedAffine | None = None,
    obs_encoder: nn.Module | None = None,
    obs_features: int | None = None,
    ensemble_size: int | None = None,
) -> FlowProposal:
    """The learned proposal (base Gaussian given ``[x_{t-1}, e(y_t)]``, conditional flow ``F``).

    Args:
        state_dim: ``d_x``.
        obs_dim: ``d_y``.
        hidden: the hidden widths of the mean network and of the flow's couplings.
        num_blocks: the flow's coupling blocks.
        scale: the base Gaussian's initial standard deviation (a float or ``(d_x,)``).
        state_normaliser: the affine map into normalised state units (``None``: none).
        obs_encoder: the observation's features ``e(y)`` (``None``: ``y`` itself).
        obs_features: the encoder's output width (``None``: ``d_y``).
        ensemble_size: independent parameter copies ``E`` (``None``: one).

    >>> x, log_q = flow_proposal(3, 2).sample(torch.zeros(2, 5, 3), torch.zeros(2, 2))
    >>> log_q.shape
    torch.Size([2, 5])
    """
    features = obs_dim if obs_features is None else obs_features
    linear = torch.cat([torch.eye(state_dim), torch.zeros(state_dim, features)], dim=1)
    inner = ResidualMLP(
        state_dim + features, state_dim, hidden, linear_weight=linear, ensemble_size=ensemble_size
    )
    if state_normaliser is None:
        base_mean: nn.Module = inner
    else:
        joint = FixedAffine(
            torch.cat([state_normaliser.shift, torch.zeros(features)]),
            torch.cat([state_normaliser.scale, torch.ones(features)]),
        )
        base_mean = Normalised(inner, joint, state_normaliser, bound=MEAN_BOUND)
    flow = _normalised_flow(
        realnvp(state_dim, features, num_blocks, hidden, ensemble_size=ensemble_size), state_normaliser
    )
    noise = DiagonalGaussianNoise(state_dim, scale, ensemble_size=ensemble_size, parameterisation="bounded")
    return FlowProposal(state_dim, obs_dim, base_mean, noise, flow, obs_encoder)


def flow_measurement(
    state_dim: int,
    obs_dim: int,
    hidden: Sequence[int] = (32,),
    num_blocks: int = 2,
    state_normaliser: FixedAffine | None = None,
    obs_normaliser: FixedAffine | None = None,
    ensemble_size: int | None = None,
) -> FlowMeasurement:
    """The learned conditional-flow measurement model ``y = G(z; x)``.

    Args:
        state_dim: ``d_x``.
        obs_dim: ``d_y``.
        hidden: the hidden widths of the conditional couplings.
        num_blocks: the flow's coupling blocks.
        state_normaliser: the affine map of the conditioning state (``None``: none).
        obs_normaliser: the affine map into normalised observation units (``None``: none).
        ensemble_size: independent parameter copies ``E`` (``None``: one).

    >>> flow_measurement(3, 2).log_prob(torch.zeros(2, 2), torch.zeros(2, 5, 3)).shape
    torch.Size([2, 5])
    """
    affine = ConditionalElementwiseAffine(obs_dim, state_dim, hidden, ensemble_size=ensemble_size)
    couplings = realnvp(obs_dim, state_dim, num_blocks, hidden, ensemble_size=ensemble_size).blocks
    mean_map = LinearMap(state_dim, obs_dim, bias=True, ensemble_size=ensemble_size)
    return FlowMeasurement(
        state_dim,
        obs_dim,
        Flow([affine, *couplings]),
        mean_map=mean_map,
        state_encoder=state_normaliser,
        normaliser=obs_normaliser,
    )


def nf_dpf(
    state_dim: int,
    obs_dim: int,
    prior: nn.Module,
    *,
    num_particles: int = 100,
    hidden: Sequence[int] = (32,),
    num_blocks: int = 2,
    dynamics_scale: float | torch.Tensor = 1.0,
    proposal_scale: float | torch.Tensor = 1.0,
    state_normaliser: FixedAffine | None = None,
    obs_normaliser: FixedAffine | None = None,
    obs_encoder: nn.Module | None = None,
    obs_features: int | None = None,
    dynamics: nn.Module | None = None,
    proposal: nn.Module | None = None,
    measurement: nn.Module | None = None,
    resampler: Resampler | str = "systematic",
    ess_threshold: float = DEFAULT_ESS_THRESHOLD,
    ensemble_size: int | None = None,
    bootstrap: bool = False,
    dynamics_linear_weight: torch.Tensor | None = None,
    defensive: nn.Module | None = None,
    birth: nn.Module | None = None,
    defensive_fraction: float = 0.1,
    jump: float = 0.01,
) -> ParticleFilter:
    """Build an NF-DPF; pass ``dynamics``/``proposal``/``measurement`` to inject known structure.

    Args:
        state_dim: ``d_x``.
        obs_dim: ``d_y``.
        prior: initial distribution (``sample(B, N)``).
        num_particles: ``N``.
        hidden: hidden widths of every network.
        num_blocks: coupling blocks per flow.
        dynamics_scale: initial base scale of the dynamics (raw state units).
        proposal_scale: initial base scale of the proposal (raw state units).
        state_normaliser: fixed normalisation of the state for the networks.
        obs_normaliser: fixed normalisation of the observation.
        obs_encoder: features of ``y`` for the proposal (default: ``obs_normaliser``).
        obs_features: width of ``obs_encoder``'s output (default ``d_y``).
        dynamics: a dynamic model replacing the learned one.
        proposal: a proposal replacing the learned one.
        measurement: a measurement model replacing the learned one.
        resampler: a :class:`~oldpf_td.modules.resampling.Resampler` or a scheme name.
        ess_threshold: fraction of ``N`` below which to resample (1: every step, the paper's
            setting, which the experiments' config passes), with a name; default ``0.5``.
        ensemble_size: ``E`` independent filters in one pass (see :mod:`oldpf_td.modules.nets`).
        bootstrap: propose from the dynamics (no proposal network: the bootstrap filter,
            weighted by the likelihood alone).
        dynamics_linear_weight: initial linear part of the learned dynamics' mean network
            (see :func:`flow_dynamics`; default the identity).
        defensive: a defensive proposal; with ``birth`` the dynamics and proposal are wrapped
            by :func:`~oldpf_td.modules.defensive.defend` (``defensive_fraction``, ``jump``).
        birth: the robust transition's birth density (needed with ``defensive``).
        defensive_fraction: the defensive share of the particles.
        jump: the robust transition's per-step re-draw probability.

    Raises:
        ValueError: if ``bootstrap`` is set together with a ``proposal``.

    >>> from tensordict import TensorDict
    >>> from oldpf_td.modules.priors import GaussianPrior
    >>> pf = nf_dpf(5, 5, GaussianPrior(torch.zeros(5), torch.eye(5)))
    >>> outputs, _ = pf.filter(TensorDict({"observation": torch.randn(1, 10, 5)}, [1, 10]))
    >>> outputs["estimate"].shape
    torch.Size([1, 10, 5])
    >>> "transition" in nf_dpf(5, 5, GaussianPrior(torch.zeros(5), torch.eye(5)), bootstrap=True).step.module
    False
    """
    if bootstrap and proposal is not None:
        raise ValueError("nf_dpf: bootstrap=True proposes from the dynamics; do not pass a proposal too")
    encoder = obs_encoder if obs_encoder is not None else obs_normaliser
    if dynamics is None:
        dynamics = flow_dynamics(
            state_dim,
            hidden,
            num_blocks,
            dynamics_scale,
            state_normaliser,
            ensemble_size,
            dynamics_linear_weight,
        )
    if proposal is None and not bootstrap:
        proposal = flow_proposal(
            state_dim,
            obs_dim,
            hidden,
            num_blocks,
            proposal_scale,
            state_normaliser,
            encoder,
            obs_features,
            ensemble_size,
        )
    if defensive is not None:
        if birth is None:
            raise ValueError("nf_dpf: a defensive proposal needs a birth density (birth=...)")
        dynamics, proposal = defend(dynamics, proposal, defensive, birth, defensive_fraction, jump)
    if measurement is None:
        measurement = flow_measurement(
            state_dim, obs_dim, hidden, num_blocks, state_normaliser, obs_normaliser, ensemble_size
        )
    return build_filter(
        dynamics=dynamics,
        measurement=measurement,
        prior=prior,
        num_particles=num_particles,
        proposal=proposal,
        resampler=resampler,
        ess_threshold=ess_threshold,
    )
