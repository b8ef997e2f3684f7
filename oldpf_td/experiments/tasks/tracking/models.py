"""Known-model and fixed-feature components for the maneuvering-target tracking task.

The true model of :mod:`oldpf_td.experiments.tasks.tracking.simulator` wrapped in the library's component
conventions, so a bootstrap particle filter with the true (or a mis-specified) model is
one call away, and so known structure can be injected into learned filters piece by piece:

- :class:`TrackingDynamics`: the true transition as a dynamic model (``sample`` only: its
  process noise is singular, see the class).
- :class:`TrackingMeasurement`: the true RSS / bearing likelihood, with the bearing residual
  wrapped to ``(-pi, pi]`` and optionally learnable sensor position and gain.
- :class:`BearingEncoder`: fixed observation features ``(scaled RSS, cos, sin)`` for networks.
- :func:`tracking_state_normaliser`: a fixed normalisation of the 5-d state for networks.
- :func:`tracking_prior`: the paper's initial particles (the pre-training states' box).
- :func:`bootstrap_tracking_filter`: a bootstrap particle filter with the true model.
- :class:`SensorInversionProposal`: a proposal driven by the observation alone (the sensor's
  form inverted), the defensive share that lets a lost tracking filter find the target again.

See ``notes/paper-protocol.md`` ("What a quick prototype of the tracking task showed") for
the reasons behind the fixed scales and the process-noise inflation.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from oldpf_td.experiments.tasks.tracking.simulator import (
    TrackingParams,
    tracking_transition,
    turn_move,
    wrap_angle,
)
from oldpf_td.modules.defensive import IndependentGaussian
from oldpf_td.modules.filter import ParticleFilter, build_filter
from oldpf_td.modules.maps import FixedAffine, check_last_dim
from oldpf_td.modules.measurement import expand_observation
from oldpf_td.modules.nets import ensemble_view, member_parameter
from oldpf_td.modules.priors import UniformBoxPrior
from oldpf_td.modules.resampling import DEFAULT_ESS_THRESHOLD, Resampler

__all__ = [
    "BearingEncoder",
    "KinematicMean",
    "SensorInversionProposal",
    "TrackingDynamics",
    "TrackingMeasurement",
    "bootstrap_tracking_filter",
    "tracking_birth",
    "tracking_prior",
    "tracking_state_normaliser",
]

STATE_DIM = 5
OBS_DIM = 2
# Fixed scales of the state normalisation: positions, velocities, turn rate.
POSITION_SCALE = 1000.0
VELOCITY_SCALE = 50.0
OMEGA_SCALE = 0.1


def _check_params(params: object) -> None:
    if not isinstance(params, TrackingParams):
        raise ValueError(f"params: expected TrackingParams, got {type(params).__name__}")


def _check_float(name: str, value: float, lower: str | None = None) -> float:
    """``value`` as a float; ``lower``: ``None``, ``"non-negative"`` or ``"positive"``."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"{name}: expected a finite float, got {value!r}")
    if (lower == "non-negative" and value < 0) or (lower == "positive" and value <= 0):
        raise ValueError(f"{name}: expected a {lower} float, got {value!r}")
    return float(value)


class TrackingDynamics(nn.Module):
    """The true maneuvering-target dynamics ``p(x_t | x_{t-1})`` as a dynamic model.

    ``sample(x_prev)`` draws the velocity noise ``u_t`` ``(..., 2)`` and the turn noise
    ``u_omega`` ``(...)`` from the global RNG (standard deviations
    ``params.velocity_noise_std`` and ``params.turn_noise_std``, both times
    ``noise_inflation``) and applies
    :func:`~oldpf_td.experiments.tasks.tracking.simulator.tracking_transition`.

    ``noise_inflation`` widens the process noise the *filter* assumes. The true noise is
    tiny (``code`` variant: std ``0.01`` on ``u_t``, ``1e-4`` on ``u_omega``), so with about
    100 particles that start in a wide box, particles that are off the target stay off it
    and the filter cannot correct; inflating the noise (about 100 times) is the practical
    setting with ``N = 100`` (``notes/paper-protocol.md``). ``1.0`` is the true model and
    ``0.0`` the noise-free transition.

    There is no ``log_prob``: the process noise enters as ``B u_t`` with ``B`` of shape
    ``(4, 2)``, so its covariance ``B Sigma B^T`` has rank 2 in 4 dimensions (and the turn
    rate is nearly deterministic given the velocity); the transition has no density on the
    5-d state space, and only a bootstrap proposal can use this model.

    With ``learn_turn`` the turn constant ``a`` is an ``nn.Parameter`` (initialised from
    ``params.a``, one per member in an ensemble): the known kinematic form with its
    constant learned, which the ELBO can move through the sampled particles.

    Args:
        params: the model (``a``, variant, noise levels).
        noise_inflation: factor on both process-noise standard deviations (``>= 0``).
        learn_turn: learn the turn constant ``a``.
        ensemble_size: ``E`` independent members (each its own ``a``), or ``None``.

    >>> from oldpf_td.experiments.tasks.tracking.simulator import initial_state, tracking_params
    >>> dyn = TrackingDynamics(tracking_params("online"), noise_inflation=100.0)
    >>> x_prev = initial_state(tracking_params("online"), 2)[:, None].expand(2, 7, 5)
    >>> dyn.sample(x_prev).shape
    torch.Size([2, 7, 5])
    >>> dyn.log_prob(x_prev, x_prev)  # doctest: +ELLIPSIS
    Traceback (most recent call last):
        ...
    NotImplementedError: TrackingDynamics has no density: ...
    """

    def __init__(
        self,
        params: TrackingParams,
        noise_inflation: float = 1.0,
        learn_turn: bool = False,
        ensemble_size: int | None = None,
    ) -> None:
        super().__init__()
        _check_params(params)
        self.params = params
        self.noise_inflation = _check_float("noise_inflation", noise_inflation, "non-negative")
        self.state_dim = STATE_DIM
        self.learn_turn, self.ensemble_size = bool(learn_turn), ensemble_size
        if self.learn_turn:
            self.a = member_parameter(torch.tensor(float(params.a)), ensemble_size)

    @property
    def velocity_noise_std(self) -> float:
        """The assumed standard deviation of each coordinate of ``u_t``."""
        return self.params.velocity_noise_std * self.noise_inflation

    @property
    def turn_noise_std(self) -> float:
        """The assumed standard deviation of ``u_omega``."""
        return self.params.turn_noise_std * self.noise_inflation

    def sample(self, x_prev: torch.Tensor) -> torch.Tensor:
        """Draw ``x_t`` for every particle of ``x_prev`` ``(..., 5)``; returns ``(..., 5)``."""
        check_last_dim(x_prev, self.state_dim, "previous state")
        lead = x_prev.shape[:-1]
        kw = {"dtype": x_prev.dtype, "device": x_prev.device}
        velocity_noise = self.velocity_noise_std * torch.randn(*lead, 2, **kw)
        turn_noise = self.turn_noise_std * torch.randn(*lead, **kw)
        if not self.learn_turn:
            return tracking_transition(x_prev, velocity_noise, turn_noise, self.params)
        a = ensemble_view(self.a.to(x_prev.dtype), self.ensemble_size, turn_noise, 0)
        return tracking_transition(x_prev, velocity_noise, turn_noise, self.params, a=a)

    def log_prob(self, x: torch.Tensor, x_prev: torch.Tensor) -> torch.Tensor:
        """Not available: the process noise covariance is singular (see the class)."""
        raise NotImplementedError(
            "TrackingDynamics has no density: the process noise enters as B u_t with B of shape (4, 2), "
            "so its covariance B Sigma B^T has rank 2 in 4 dimensions (and omega_t is a deterministic "
            "function of v_{t-1} up to tiny noise); use it only with a bootstrap proposal (proposal=None)"
        )

    def extra_repr(self) -> str:
        a = f"learned (from {self.params.a})" if self.learn_turn else self.params.a
        return f"a={a}, variant={self.params.variant!r}, noise_inflation={self.noise_inflation}"


class KinematicMean(nn.Module):
    """A grey-box dynamics mean: the coordinated-turn kinematics plus a learned correction.

    ``mean(x) = k(x) + learned(x) - x``, where ``k`` moves the position along the velocity and
    turns the velocity at the state's own turn rate over one sampling period
    (:func:`~oldpf_td.experiments.tasks.tracking.simulator.turn_move`), keeping the turn rate, and
    ``learned`` is a
    generic mean network that starts at the identity (the NF-DPF's): the model starts as the
    kinematics, and what it learns is the correction. Only the physics a user of a tracker
    knows is built in (a target moves with its velocity and turns at its turn rate); how the
    turn rate evolves, and everything else, is learned. The velocity then stays what moves
    the position, so the observations keep constraining it.

    Args:
        learned: the learned mean ``(..., 5) -> (..., 5)``.
        sampling_period: ``Ts`` of the kinematics.

    At the start (the identity learned) it is the simulator's own move:

    >>> mean = KinematicMean(nn.Identity(), 5.0)
    >>> x = torch.tensor([[0.0, 0.0, 10.0, 0.0, 0.0], [3.0, 1.0, 10.0, -2.0, 0.1]])
    >>> torch.allclose(mean(x)[:, :4], turn_move(x[:, 4], x[:, :4], 5.0)), mean(x)[0].tolist()
    (True, [50.0, 0.0, 10.0, 0.0, 0.0])
    """

    def __init__(self, learned: nn.Module, sampling_period: float) -> None:
        super().__init__()
        self.learned = learned
        self.sampling_period = _check_float("sampling_period", sampling_period, "positive")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        check_last_dim(x, STATE_DIM, "previous state")
        moved = torch.cat([turn_move(x[..., 4], x[..., :4], self.sampling_period), x[..., 4:]], -1)
        return moved + (self.learned(x) - x)


class TrackingMeasurement(nn.Module):
    """The true RSS / bearing likelihood ``p(y_t | x_t)``, with optional learnable structure.

    ``h(x) = (g - 5 beta log10(||p - r||^2), atan2(p2 - r2, p1 - r1))`` with ``p`` the
    position, ``r`` the sensor and ``g = 10 log10(P0)`` the gain in dB; the residual is
    ``(y1 - h1(x), wrap_angle(y2 - h2(x)))`` (the bearing residual wrapped to ``(-pi, pi]``,
    so an observation just below ``pi`` and a particle just above ``-pi`` are close), and
    ``log p(y | x) = params.measurement_noise_log_prob(residual / s) - 2 log s`` with
    ``s = noise_scale`` (the noise law scaled by ``s`` in both coordinates).

    ``h`` is computed here rather than by
    :func:`~oldpf_td.experiments.tasks.tracking.simulator.measurement_function` so that the sensor,
    the gain and
    ``beta`` can be tensors: with ``learn_sensor`` the sensor position ``r`` is an
    ``nn.Parameter`` (initialised from ``params.sensor``), with ``learn_gain`` the gain ``g``
    and the path-loss exponent ``beta`` are (initialised from ``params.p0`` and
    ``params.beta``). Otherwise they are buffers (the known model). This is the "inject known
    structure" measurement model: the functional form is known, its constants are learned.

    Args:
        params: the model (sensor, ``P0``, ``beta``, measurement-noise law).
        learn_sensor: learn the sensor position ``r``.
        learn_gain: learn the gain ``g`` (dB) and ``beta``.
        noise_scale: factor ``s > 0`` on the measurement noise (``> 1`` widens it).
        ensemble_size: ``E`` independent members (each its own learned sensor, gain and
            ``beta``; see :mod:`oldpf_td.modules.nets`), or ``None`` for one.

    >>> from oldpf_td.experiments.tasks.tracking.simulator import TrackingParams
    >>> m = TrackingMeasurement(TrackingParams())
    >>> x = torch.tensor([[[12.0, 2.0, 0.0, 0.0, 0.0]]])           # 10 m east of the sensor
    >>> m.predict(x)
    tensor([[[-20.,   0.]]])
    >>> m.log_prob(torch.tensor([[-20.0, 0.0]]), x).shape
    torch.Size([1, 1])
    >>> sorted(n for n, _ in TrackingMeasurement(TrackingParams(), learn_sensor=True).named_parameters())
    ['sensor']
    """

    def __init__(
        self,
        params: TrackingParams,
        learn_sensor: bool = False,
        learn_gain: bool = False,
        noise_scale: float = 1.0,
        ensemble_size: int | None = None,
    ) -> None:
        super().__init__()
        _check_params(params)
        self.ensemble_size = ensemble_size
        self.params = params
        self.obs_dim, self.state_dim = OBS_DIM, STATE_DIM
        self.noise_scale = _check_float("noise_scale", noise_scale, "positive")
        sensor = torch.tensor(params.sensor, dtype=torch.float32)
        gain_db = torch.tensor(10.0 * math.log10(params.p0), dtype=torch.float32)
        beta = torch.tensor(params.beta, dtype=torch.float32)
        self.learn_sensor, self.learn_gain = bool(learn_sensor), bool(learn_gain)
        self._register("sensor", sensor, self.learn_sensor)
        self._register("gain_db", gain_db, self.learn_gain)
        self._register("beta", beta, self.learn_gain)

    def _register(self, name: str, value: torch.Tensor, learnable: bool) -> None:
        if learnable:
            self.register_parameter(name, member_parameter(value, self.ensemble_size))
        else:
            self.register_buffer(name, value)

    def _constant(self, name: str, like: torch.Tensor, event_dims: int) -> torch.Tensor:
        """A constant as a tensor broadcasting against ``like`` (per member when learned in an ensemble)."""
        members = self.ensemble_size if name in self._parameters else None
        return ensemble_view(getattr(self, name).to(like.dtype), members, like, event_dims)

    def predict(self, x: torch.Tensor) -> torch.Tensor:
        """The noise-free measurement ``h(x)``: ``(..., 5) -> (..., 2)`` (RSS in dB, bearing in rad).

        In an ensemble, ``x`` is ``(B, ..., 5)`` with ``B`` a multiple of ``E`` (member-contiguous rows).
        """
        check_last_dim(x, self.state_dim, "state")
        position = x[..., :2]
        diff = position - self._constant("sensor", position, 1)
        diff1, diff2 = diff[..., 0], diff[..., 1]
        sq = (diff1**2 + diff2**2).clamp_min(torch.finfo(x.dtype).tiny)
        gain, beta = self._constant("gain_db", diff1, 0), self._constant("beta", diff1, 0)
        rss = gain - 5.0 * beta * torch.log10(sq)
        bearing = torch.atan2(diff2, diff1)
        return torch.stack([rss, bearing], dim=-1)

    @property
    def noise_std(self) -> float:
        """The standard deviation of each coordinate of the measurement noise, ``noise_scale``
        included (the mixture's overall one for the ``paper`` variant): the spread a Gaussian
        proposal such as :class:`~oldpf_td.modules.linearised.LinearisedGaussianProposal` uses.

        >>> from oldpf_td.experiments.tasks.tracking.simulator import TrackingParams
        >>> round(TrackingMeasurement(TrackingParams(), noise_scale=2.0).noise_std, 4)
        0.5797
        """
        return self.params.measurement_noise_std * self.noise_scale

    def constants(self, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(sensor, gain_db, beta)`` broadcasting against ``like`` ``(B, ...)`` (per member).

        Shapes ``(B or 1, 1, ..., 2)``, ``(B or 1, 1, ...)`` and the same: the sensor keeps its
        last dimension, the two scalars broadcast against ``like[..., 0]``.
        """
        return (
            self._constant("sensor", like, 1),
            self._constant("gain_db", like[..., 0], 0),
            self._constant("beta", like[..., 0], 0),
        )

    def residual(self, y: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """The residual ``(y1 - h1(x), wrap_angle(y2 - h2(x)))``.

        Args:
            y: observation ``(B, 2)`` (or already ``(B, N, 2)``).
            x: particles ``(B, N, 5)``.

        Returns:
            ``(B, N, 2)``.
        """
        check_last_dim(y, self.obs_dim, "observation")
        y = expand_observation(y, x)
        diff = y - self.predict(x)
        return torch.stack([diff[..., 0], wrap_angle(diff[..., 1])], dim=-1)

    def log_prob(self, y: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """``log p(y | x)`` for ``y`` ``(B, 2)`` and particles ``x`` ``(B, N, 5)``: ``(B, N)``."""
        residual = self.residual(y, x)
        s = self.noise_scale
        if s == 1.0:
            return self.params.measurement_noise_log_prob(residual)
        return self.params.measurement_noise_log_prob(residual / s) - 2.0 * math.log(s)

    def extra_repr(self) -> str:
        return (
            f"variant={self.params.variant!r}, learn_sensor={self.learn_sensor}, "
            f"learn_gain={self.learn_gain}, noise_scale={self.noise_scale}"
        )


class SensorInversionProposal(nn.Module):
    """A proposal from the observation alone: the sensor's form inverted, then a velocity guess.

    Given ``y_t = (rss, bearing)`` and a :class:`TrackingMeasurement` (its sensor ``r``, gain
    ``g`` and path-loss exponent ``beta``, read detached: this proposal learns nothing), it
    draws

    - the log-range ``l ~ N((g - rss) ln 10 / (10 beta), s_l**2)`` with
      ``s_l = inflation * sigma ln 10 / (10 beta)`` (the RSS noise ``sigma`` mapped to
      log-range and widened by ``inflation``);
    - the bearing ``theta ~ N(bearing, (inflation * sigma)**2)``;
    - the position ``p = r + e^l (cos theta, sin theta)``;
    - the velocity ``v ~ N((p - p_prev) / Ts, velocity_std**2 I)``: the chord from the
      particle's previous position, so a particle one step after re-acquisition moves on
      with the target;
    - the turn rate ``omega ~ N(omega_prev, turn_std**2)``.

    ``log q`` is exact: ``log N(l) + log N_wrapped(theta) - 2 l`` for the position (the
    polar change of variables, ``dp = e^{2l} dl dtheta``; the bearing density wraps over
    ``2 pi``), plus the two Gaussian terms. With the measurement's form known this is the
    defensive share of :class:`~oldpf_td.modules.defensive.MixtureProposal` that lets a lost
    filter re-acquire the target in a step or two.

    Args:
        measurement: the known-form measurement model whose constants are inverted.
        inflation: widening of the measurement noise (``> 0``; 2 by default).
        velocity_std: spread of the velocity around the chord (m/s).
        turn_std: spread of the turn rate around the particle's previous one (rad/s).

    >>> from oldpf_td.experiments.tasks.tracking.simulator import TrackingParams
    >>> q = SensorInversionProposal(TrackingMeasurement(TrackingParams()))
    >>> y = torch.tensor([[-60.0, 0.5]])                        # 1 km from the sensor
    >>> x, log_q = q.sample(torch.zeros(1, 4000, 5), y)
    >>> round((x[..., :2] - 2.0).norm(dim=-1).median().item(), -2)
    1000.0
    >>> torch.allclose(log_q, q.log_prob(x, torch.zeros(1, 4000, 5), y), atol=1e-3)
    True
    """

    def __init__(
        self,
        measurement: TrackingMeasurement,
        inflation: float = 2.0,
        velocity_std: float = 20.0,
        turn_std: float = 0.02,
    ) -> None:
        super().__init__()
        if not isinstance(measurement, TrackingMeasurement):
            raise ValueError(
                f"measurement: expected a TrackingMeasurement, got {type(measurement).__name__}"
            )
        self._measurement = (measurement,)  # a reference: its constants are not this proposal's
        self.state_dim, self.obs_dim = STATE_DIM, OBS_DIM
        self.inflation = _check_float("inflation", inflation, "positive")
        self.velocity_std = _check_float("velocity_std", velocity_std, "positive")
        self.turn_std = _check_float("turn_std", turn_std, "positive")
        self.noise_std = measurement.noise_std
        self.period = measurement.params.sampling_period

    def _polar(self, x_prev: torch.Tensor, y: torch.Tensor):
        """Per particle: the sensor, the log-range mean and spread, the bearing and its spread."""
        check_last_dim(x_prev, self.state_dim, "previous state")
        check_last_dim(y, self.obs_dim, "observation")
        sensor, gain, beta = (c.detach() for c in self._measurement[0].constants(x_prev))
        y = expand_observation(y, x_prev)
        log_range_mean = (gain - y[..., 0]) * (math.log(10.0) / 10.0) / beta
        log_range_std = self.inflation * self.noise_std * (math.log(10.0) / 10.0) / beta
        return sensor, log_range_mean, log_range_std, y[..., 1], self.inflation * self.noise_std

    def sample(self, x_prev: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Draw one particle per row of ``x_prev`` ``(B, N, 5)`` given ``y`` ``(B, 2)``."""
        sensor, l_mean, l_std, bearing, b_std = self._polar(x_prev, y)
        noise = torch.randn(*x_prev.shape[:-1], 5, dtype=x_prev.dtype, device=x_prev.device)
        log_range = l_mean + l_std * noise[..., 0]
        theta = bearing + b_std * noise[..., 1]
        position = sensor + log_range.exp().unsqueeze(-1) * torch.stack([theta.cos(), theta.sin()], -1)
        chord = (position - x_prev[..., :2]) / self.period
        velocity = chord + self.velocity_std * noise[..., 2:4]
        omega = x_prev[..., 4] + self.turn_std * noise[..., 4]
        x = torch.cat([position, velocity, omega.unsqueeze(-1)], -1)
        return x, self.log_prob(x, x_prev, y)

    def log_prob(self, x: torch.Tensor, x_prev: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """``log q(x | x_prev, y)`` for ``x`` ``(B, N, 5)``."""
        check_last_dim(x, self.state_dim, "state")
        sensor, l_mean, l_std, bearing, b_std = self._polar(x_prev, y)
        diff = x[..., :2] - sensor
        sq = (diff[..., 0] ** 2 + diff[..., 1] ** 2).clamp_min(torch.finfo(x.dtype).tiny)
        log_range = 0.5 * sq.log()
        theta = wrap_angle(torch.atan2(diff[..., 1], diff[..., 0]) - bearing)
        position = _normal_log_prob(log_range - l_mean, l_std) + _wrapped_normal_log_prob(theta, b_std)
        chord = (x[..., :2] - x_prev[..., :2]) / self.period
        velocity = _normal_log_prob(x[..., 2:4] - chord, self.velocity_std).sum(-1)
        omega = _normal_log_prob(x[..., 4] - x_prev[..., 4], self.turn_std)
        return position - 2.0 * log_range + velocity + omega

    def extra_repr(self) -> str:
        return f"inflation={self.inflation}, velocity_std={self.velocity_std}, turn_std={self.turn_std}"


def _normal_log_prob(residual: torch.Tensor, std: torch.Tensor | float) -> torch.Tensor:
    std = torch.as_tensor(std, dtype=residual.dtype, device=residual.device)
    return -0.5 * (residual / std) ** 2 - std.log() - 0.5 * math.log(2.0 * math.pi)


def _wrapped_normal_log_prob(angle: torch.Tensor, std: float) -> torch.Tensor:
    """The wrapped normal's log-density at ``angle`` in ``(-pi, pi]`` (three windings)."""
    terms = torch.stack([_normal_log_prob(angle + k * 2.0 * math.pi, std) for k in (-1, 0, 1)])
    return torch.logsumexp(terms, 0)


class BearingEncoder(nn.Module):
    """Fixed features of a tracking observation for networks: ``(..., 2) -> (..., 3)``.

    ``(rss, bearing) -> ((rss - rss_shift) / rss_scale, cos(bearing), sin(bearing))``.
    The RSS sits around ``-60`` dB (targets about 1 km from the sensor) and varies by a
    few dB, so the defaults bring it to order one. The bearing is given as ``(cos, sin)``:
    the raw angle jumps by ``2 pi`` where the target crosses the ``+-pi`` ray (the
    simulator does not unwrap it), which a network would see as a huge, meaningless change;
    ``(cos, sin)`` is continuous there.

    Args:
        rss_shift: subtracted from the RSS (dB).
        rss_scale: divides the shifted RSS (dB, ``> 0``).

    >>> enc = BearingEncoder()
    >>> enc(torch.tensor([-50.0, 0.0]))
    tensor([1., 1., 0.])
    >>> enc.out_features
    3
    """

    out_features = 3
    in_features = OBS_DIM

    def __init__(self, rss_shift: float = -60.0, rss_scale: float = 10.0) -> None:
        super().__init__()
        self.rss_shift = _check_float("rss_shift", rss_shift)
        self.rss_scale = _check_float("rss_scale", rss_scale, "positive")

    def forward(self, y: torch.Tensor) -> torch.Tensor:
        check_last_dim(y, OBS_DIM, "observation")
        rss = (y[..., 0] - self.rss_shift) / self.rss_scale
        bearing = y[..., 1]
        return torch.stack([rss, torch.cos(bearing), torch.sin(bearing)], dim=-1)

    def extra_repr(self) -> str:
        return f"rss_shift={self.rss_shift}, rss_scale={self.rss_scale}"


def tracking_state_normaliser(states: torch.Tensor | None = None) -> FixedAffine:
    """A fixed normalisation ``x -> (x - shift) / scale`` of the 5-d tracking state for networks.

    Without ``states``: shift 0 and scales ``1000`` (positions, about 1 km), ``50``
    (velocities, speed 55) and ``0.1`` (turn rate, ``|a| / 55`` is about ``0.09``). With
    ``states`` ``(..., 5)`` (the pre-training data), positions and velocities use that
    data's per-dimension mean and standard deviation instead. The turn rate always keeps
    shift 0 and scale ``0.1``: in the pre-training data it is nearly constant (spread about
    ``1e-4``), so standardising it by its spread would put the online value (the sign of
    ``a`` flips) about 1,800 standard deviations away, far outside anything a network saw.

    Args:
        states: optional pre-training states ``(..., 5)``.

    Returns:
        A :class:`~oldpf_td.modules.maps.FixedAffine` over 5 dimensions.

    >>> norm = tracking_state_normaliser()
    >>> norm(torch.tensor([1000.0, -500.0, 50.0, 0.0, -0.09]))
    tensor([ 1.0000, -0.5000,  1.0000,  0.0000, -0.9000])
    """
    shift = torch.zeros(STATE_DIM)
    scale = torch.tensor([POSITION_SCALE] * 2 + [VELOCITY_SCALE] * 2 + [OMEGA_SCALE])
    if states is None:
        return FixedAffine(shift, scale)
    _check_states(states)
    flat = states.detach().reshape(-1, STATE_DIM).to(torch.float64)
    if flat.shape[0] < 2:
        raise ValueError(f"states: expected at least 2 states to estimate a spread, got {flat.shape[0]}")
    shift = shift.to(states.dtype)
    scale = scale.to(states.dtype)
    mean, std = flat.mean(0), flat.std(0)
    # A degenerate spread falls back to the fixed scale of that dimension.
    std = torch.where(std > 0, std, scale.to(torch.float64))
    shift[:4] = mean[:4].to(states.dtype)
    scale[:4] = std[:4].to(states.dtype)
    return FixedAffine(shift, scale)


def _check_states(states: object) -> None:
    if not isinstance(states, torch.Tensor) or not states.is_floating_point() or states.dim() < 1:
        raise ValueError(f"states: expected a floating-point tensor of shape (..., 5), got {states!r:.80}")
    check_last_dim(states, STATE_DIM, "states")
    if states.numel() == 0:
        raise ValueError("states: expected at least one state")
    if not bool(torch.isfinite(states).all()):
        raise ValueError("states: expected finite values")


def tracking_birth(params: TrackingParams, spread: float = 2.0) -> IndependentGaussian:
    """A broad density over the tracking state: where a target may (re-)appear.

    Centred on the sensor with zero velocity and turn rate; its scales are ``spread`` times
    the fixed normalisation scales (positions ``1000`` m, velocities ``50`` m/s, turn rate
    ``0.1`` rad/s): with the default, 2 km around the sensor, whose RSS reach it covers. The
    birth density of a :class:`~oldpf_td.modules.defensive.RobustTransition`.

    >>> from oldpf_td.experiments.tasks.tracking.simulator import TrackingParams
    >>> tracking_birth(TrackingParams()).scale.tolist()
    [2000.0, 2000.0, 100.0, 100.0, 0.20000000298023224]
    """
    _check_params(params)
    spread = _check_float("spread", spread, "positive")
    mean = torch.tensor([*params.sensor, 0.0, 0.0, 0.0])
    scale = spread * torch.tensor([POSITION_SCALE] * 2 + [VELOCITY_SCALE] * 2 + [OMEGA_SCALE])
    return IndependentGaussian(mean, scale)


def tracking_prior(pretrain_states: torch.Tensor) -> UniformBoxPrior:
    """The paper's initial particles: uniform over the pre-training states' box.

    The box spans the per-dimension minimum and maximum of all pre-training states
    ``(..., 5)``, the turn rate included (as the published code does). In the ``code``
    variant the transition recomputes the turn rate from the velocity, so the prior's
    turn-rate range does not matter there, even though the online turn rate (``a < 0``)
    lies outside it.

    >>> from oldpf_td.experiments.tasks.tracking.simulator import simulate_tracking, tracking_params
    >>> g = torch.Generator().manual_seed(0)
    >>> data = simulate_tracking(tracking_params("pretrain"), 4, 20, generator=g)
    >>> tracking_prior(data["state"]).sample(2, 3).shape
    torch.Size([2, 3, 5])
    """
    _check_states(pretrain_states)
    return UniformBoxPrior.from_states(pretrain_states.detach())


def bootstrap_tracking_filter(
    params: TrackingParams,
    num_particles: int,
    prior: nn.Module,
    noise_inflation: float = 1.0,
    resampler: Resampler | str = "systematic",
    ess_threshold: float = DEFAULT_ESS_THRESHOLD,
) -> ParticleFilter:
    """A bootstrap particle filter with the tracking model ``params``.

    Dynamics :class:`TrackingDynamics` (process noise inflated by ``noise_inflation``) and
    measurement :class:`TrackingMeasurement`; ``params`` may be the true online model or a
    mis-specified one (for example the pre-training ``a = +5`` on the ``a = -5`` stream).

    Args:
        params: the model the filter believes.
        num_particles: ``N``.
        prior: initial particles (``sample(B, N)``), e.g. :func:`tracking_prior`.
        noise_inflation: see :class:`TrackingDynamics`.
        resampler: a :class:`~oldpf_td.modules.resampling.Resampler` or a scheme name.
        ess_threshold: resample where ESS < ``ess_threshold * N`` (when ``resampler`` is a name;
            the experiments' baseline passes ``1.0``, every step).

    >>> from tensordict import TensorDict
    >>> from oldpf_td.experiments.tasks.tracking.simulator import simulate_tracking, tracking_params
    >>> g = torch.Generator().manual_seed(0)
    >>> prior = tracking_prior(simulate_tracking(tracking_params("pretrain"), 4, 20, generator=g)["state"])
    >>> pf = bootstrap_tracking_filter(tracking_params("online"), 64, prior, noise_inflation=100.0)
    >>> stream = simulate_tracking(tracking_params("online"), 1, 5, generator=g)
    >>> outputs, particles = pf.filter(stream.select("observation"))
    >>> outputs["estimate"].shape, particles.batch_size
    (torch.Size([1, 5, 5]), torch.Size([1, 64]))
    """
    return build_filter(
        dynamics=TrackingDynamics(params, noise_inflation=noise_inflation),
        measurement=TrackingMeasurement(params),
        prior=prior,
        num_particles=num_particles,
        resampler=resampler,
        ess_threshold=ess_threshold,
    )
