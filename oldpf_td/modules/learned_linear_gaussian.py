"""Linear Gaussian models with learned matrices, and their locally optimal proposal.

A filter that knows the *form* of a linear Gaussian state-space model,

    x_t = A x_{t-1} + N(0, diag(q**2)),    y_t = C x_t + N(0, diag(r**2)),

but learns ``A`` and ``C`` (and, optionally, the noise scales), is the linear
Gaussian analogue of the tracking filter with known forms
(``filter.dynamics=known``): it isolates what online learning can identify
from what a generic flow filter can represent. :func:`learned_linear_gaussian`
builds its dynamics and measurement from the library's parts (ensembles
included); :class:`LinearGaussianProposal` draws from ``p(x_t | x_{t-1}, y_t)``
exactly, so that each particle's incremental weight is ``p(y_t | x_{t-1})``.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch
from torch import nn

from oldpf_td.modules.dynamics import FlowDynamics
from oldpf_td.modules.linear_gaussian import LGSSMParams
from oldpf_td.modules.maps import LinearMap, check_last_dim
from oldpf_td.modules.measurement import GaussianMeasurement, expand_observation
from oldpf_td.modules.noise import DiagonalGaussianNoise, standard_normal_log_prob

__all__ = ["LEARNABLE", "LinearGaussianProposal", "learned_linear_gaussian", "linear_gaussian_values"]


def _diagonal_scale(cov: torch.Tensor, name: str) -> torch.Tensor:
    off_diagonal = cov - torch.diag_embed(cov.diagonal())
    if bool(off_diagonal.abs().max() > 0):
        raise ValueError(f"{name}: expected a diagonal covariance, got {cov.tolist()}")
    return cov.diagonal().sqrt()


#: What :func:`learned_linear_gaussian` can learn, by name: ``A``, ``C``, and the diagonal noise
#: covariances ``Q`` (the process noise, of the dynamics) and ``R`` (the observation noise).
LEARNABLE = ("transition", "emission", "process_noise", "observation_noise")


def _learned(learn: Iterable[str] | None, learn_noise: bool) -> frozenset[str]:
    """The names to learn: ``learn``, or the default (``A`` and ``C``, the noises with ``learn_noise``)."""
    if learn is None:
        noise = ("process_noise", "observation_noise") if learn_noise else ()
        return frozenset(("transition", "emission", *noise))
    if learn_noise:
        raise ValueError(
            "learn_noise=True is the shorthand for learn=('transition', 'emission', 'process_noise', "
            "'observation_noise'): give learn or learn_noise, not both"
        )
    if isinstance(learn, str):
        learn = (learn,)
    names = list(learn)
    unknown = [name for name in names if name not in LEARNABLE]
    if unknown:
        raise ValueError(
            f"learn: unknown {', '.join(map(repr, unknown))}; the accepted names are "
            f"{', '.join(map(repr, LEARNABLE))}"
        )
    return frozenset(names)


def learned_linear_gaussian(
    params: LGSSMParams,
    ensemble_size: int | None = None,
    learn_noise: bool = False,
    *,
    learn: Iterable[str] | None = None,
    noise_parameterisation: str = "log",
) -> tuple[FlowDynamics, GaussianMeasurement]:
    """Dynamics and measurement of the linear Gaussian form, started at ``params``.

    By default ``A`` and ``C`` are learned (one copy per member of an ensemble) and the noise
    scales are fixed at ``params``' unless ``learn_noise``. Fixing the process noise pins the
    scale of the latent state, which the observations alone cannot. ``learn`` chooses instead,
    from :data:`LEARNABLE`: ``"transition"`` (``A``), ``"emission"`` (``C``),
    ``"process_noise"`` (the standard deviations of ``Q``) and ``"observation_noise"`` (those of
    ``R``). What is not learned is fixed: a matrix keeps its parameter with
    ``requires_grad=False``, a noise holds its scale in a buffer (shared by the members).
    :func:`linear_gaussian_values` reads the values back.

    Args:
        params: the initial model (its covariances must be diagonal).
        ensemble_size: independent copies ``E`` (``None``: one model).
        learn_noise: learn the log-scales of both noises too; the shorthand for
            ``learn=LEARNABLE``, and refused beside ``learn``.
        learn: the names of what learns (any of :data:`LEARNABLE`; ``()``: nothing), in place
            of the default.
        noise_parameterisation: the noises' log-scale parameterisation (see
            :class:`~oldpf_td.modules.noise.DiagonalGaussianNoise`): ``"log"`` (the default,
            unbounded) or ``"bounded"`` (inside ``[-9, 8]``, the experiments' setting).

    Raises:
        ValueError: an unknown name in ``learn`` (the message names the accepted ones), or
            ``learn`` beside ``learn_noise=True``.

    >>> from oldpf_td.data.lgssm import lgssm_params
    >>> dynamics, measurement = learned_linear_gaussian(lgssm_params(2, "pretrain", "paper"), 3)
    >>> dynamics.mean_map.layer.weight.shape, measurement.mean_map.layer.weight.shape
    (torch.Size([3, 2, 2]), torch.Size([3, 2, 2]))
    >>> dynamics, measurement = learned_linear_gaussian(
    ...     lgssm_params(2), learn=("transition", "process_noise"))
    >>> [n for n, p in [*dynamics.named_parameters(), *measurement.named_parameters()] if p.requires_grad]
    ['mean_map.layer.weight', 'noise.raw']
    """
    learned = _learned(learn, learn_noise)
    q = _diagonal_scale(params.transition_cov, "transition_cov")
    r = _diagonal_scale(params.emission_cov, "emission_cov")
    dx, dy = q.shape[0], r.shape[0]

    def noise(dim: int, scale: torch.Tensor, name: str) -> DiagonalGaussianNoise:
        return DiagonalGaussianNoise(
            dim,
            scale,
            learnable=name in learned,
            ensemble_size=ensemble_size,
            parameterisation=noise_parameterisation,
        )

    dynamics = FlowDynamics(
        dx,
        LinearMap(dx, dx, params.transition, learnable="transition" in learned, ensemble_size=ensemble_size),
        noise(dx, q, "process_noise"),
    )
    measurement = GaussianMeasurement(
        dx,
        dy,
        LinearMap(dx, dy, params.emission, learnable="emission" in learned, ensemble_size=ensemble_size),
        noise(dy, r, "observation_noise"),
    )
    return dynamics, measurement


def linear_gaussian_values(
    dynamics: FlowDynamics, measurement: GaussianMeasurement
) -> dict[str, torch.Tensor]:
    """The current values of a linear Gaussian form, as plain detached tensors, by the names of
    :data:`LEARNABLE`: ``"transition"`` ``A`` ``(dx, dx)``, ``"emission"`` ``C`` ``(dy, dx)``,
    ``"process_noise"`` the covariance ``Q`` ``(dx, dx)`` and ``"observation_noise"`` ``R``
    ``(dy, dy)`` (covariances, not scales; the noises' inflation included). With an ensemble
    every value has a leading member dimension ``E`` (a shared value repeated).

    Args:
        dynamics: the dynamics of :func:`learned_linear_gaussian` (a linear map, diagonal noise).
        measurement: its measurement.

    >>> from oldpf_td.data.lgssm import lgssm_params
    >>> params = lgssm_params(2)
    >>> values = linear_gaussian_values(*learned_linear_gaussian(params))
    >>> torch.equal(values["transition"], params.transition)
    True
    >>> torch.allclose(values["process_noise"], params.transition_cov)
    True
    """
    transition_map, transition_noise = _parts(dynamics, "dynamics")
    emission_map, emission_noise = _parts(measurement, "measurement")
    values = {
        "transition": _member_linear(transition_map)[0],
        "emission": _member_linear(emission_map)[0],
        "process_noise": torch.diag_embed(transition_noise.variance.reshape(-1, transition_noise.dim)),
        "observation_noise": torch.diag_embed(emission_noise.variance.reshape(-1, emission_noise.dim)),
    }
    sizes = (transition_map.layer, emission_map.layer, transition_noise, emission_noise)
    members = max(value.shape[0] for value in values.values())
    with torch.no_grad():
        if all(part.ensemble_size is None for part in sizes):
            return {name: value[0].clone() for name, value in values.items()}
        return {name: value.expand(members, *value.shape[1:]).clone() for name, value in values.items()}


def _member_linear(linear: LinearMap) -> tuple[torch.Tensor, torch.Tensor]:
    """``(weight, bias)`` of each member: ``(E, out, in)`` and ``(E, out)`` (``E = 1`` when shared)."""
    layer = linear.layer
    return layer.weight.reshape(-1, linear.out_dim, linear.in_dim), layer.bias.reshape(-1, linear.out_dim)


def _parts(model: nn.Module, name: str) -> tuple[LinearMap, DiagonalGaussianNoise]:
    mean_map, noise = getattr(model, "mean_map", None), getattr(model, "noise", None)
    if getattr(model, "flow", None) is not None or not (
        isinstance(mean_map, LinearMap) and isinstance(noise, DiagonalGaussianNoise)
    ):
        raise ValueError(
            f"{name}: expected a linear map with diagonal Gaussian noise and no flow "
            f"(see learned_linear_gaussian), got {type(model).__name__}"
        )
    return mean_map, noise


class LinearGaussianProposal(nn.Module):
    """The locally optimal proposal ``p(x_t | x_{t-1}, y_t)`` of a linear Gaussian model.

    With ``P = Q^{-1} + C^T R^{-1} C`` the proposal is ``N(P^{-1} (Q^{-1} A x_{t-1} +
    C^T R^{-1} (y_t - c)), P^{-1})`` (``c`` the measurement's bias), drawn by
    reparameterisation, so gradients reach ``A``, ``C`` and the noise scales. The
    models are read, not owned: their parameters belong to the filter's dynamics
    and measurement components, so freezing "proposal" freezes nothing.

    Args:
        dynamics: ``FlowDynamics`` with a :class:`LinearMap` mean, diagonal Gaussian
            noise and no flow (e.g. from :func:`learned_linear_gaussian`).
        measurement: ``GaussianMeasurement`` of the same kind.

    >>> from oldpf_td.data.lgssm import lgssm_params
    >>> q = LinearGaussianProposal(*learned_linear_gaussian(lgssm_params(2)))
    >>> x, log_q = q.sample(torch.zeros(4, 10, 2), torch.zeros(4, 2))
    >>> x.shape, log_q.shape
    (torch.Size([4, 10, 2]), torch.Size([4, 10]))
    """

    def __init__(self, dynamics: FlowDynamics, measurement: GaussianMeasurement) -> None:
        super().__init__()
        if measurement.state_dim != dynamics.state_dim:
            raise ValueError(
                f"measurement: expected state dimension {dynamics.state_dim}, got {measurement.state_dim}"
            )
        self.state_dim, self.obs_dim = dynamics.state_dim, measurement.obs_dim
        # A tuple: the parts are read, not registered as submodules.
        self._parts = (*_parts(dynamics, "dynamics"), *_parts(measurement, "measurement"))

    def _moments(
        self, x_prev: torch.Tensor, y: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Mean ``(E, M * N, d_x)``, Cholesky factor of the precision ``(E, d_x, d_x)``, ``E``."""
        check_last_dim(x_prev, self.state_dim, "previous state")
        check_last_dim(y, self.obs_dim, "observation")
        transition_map, transition_noise, emission_map, emission_noise = self._parts
        emission, emission_bias = _member_linear(emission_map)
        inv_q = torch.exp(-2.0 * transition_noise.member_log_scale())
        inv_r = torch.exp(-2.0 * emission_noise.member_log_scale())
        members = max(emission.shape[0], inv_q.shape[0], inv_r.shape[0])
        if x_prev.shape[0] % members:
            raise ValueError(
                f"previous state of shape {tuple(x_prev.shape)}: leading dimension must be a "
                f"multiple of the ensemble size {members}"
            )
        emission = emission.expand(members, -1, -1)
        inv_q, inv_r = inv_q.expand(members, -1), inv_r.expand(members, -1)
        precision = torch.diag_embed(inv_q) + emission.mT @ (inv_r.unsqueeze(-1) * emission)
        cholesky = torch.linalg.cholesky(precision)
        prior_mean = transition_map(x_prev).reshape(members, -1, self.state_dim)
        residual = expand_observation(y, x_prev).reshape(members, -1, self.obs_dim)
        residual = residual - emission_bias.expand(members, -1).unsqueeze(1)
        information = prior_mean * inv_q.unsqueeze(1) + (residual * inv_r.unsqueeze(1)) @ emission
        mean = torch.cholesky_solve(information.mT, cholesky).mT
        return mean, cholesky, members

    def sample(self, x_prev: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Draw one particle per ``x_prev`` row ``(B, N, d_x)`` given ``y`` ``(B, d_y)``, with ``log q``."""
        mean, cholesky, _ = self._moments(x_prev, y)
        z = torch.randn_like(mean)
        # x = mean + L^{-T} z has covariance (L L^T)^{-1} = P^{-1}.
        x = mean + torch.linalg.solve_triangular(cholesky.mT, z.mT, upper=True).mT
        log_q = standard_normal_log_prob(z) + cholesky.diagonal(dim1=-2, dim2=-1).log().sum(-1, keepdim=True)
        return x.reshape(x_prev.shape), log_q.reshape(x_prev.shape[:-1])

    def log_prob(self, x: torch.Tensor, x_prev: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """``log q(x | x_prev, y)`` for ``x`` of the shape of ``x_prev``."""
        check_last_dim(x, self.state_dim, "state")
        mean, cholesky, members = self._moments(x_prev, y)
        z = (x.reshape(members, -1, self.state_dim) - mean) @ cholesky
        log_q = standard_normal_log_prob(z) + cholesky.diagonal(dim1=-2, dim2=-1).log().sum(-1, keepdim=True)
        return log_q.reshape(x.shape[:-1])
