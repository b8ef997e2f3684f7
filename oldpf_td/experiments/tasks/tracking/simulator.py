"""Non-linear maneuvering-target tracking model: parameters, model functions and simulator.

The state is ``x = (x1, x2, v1, v2, omega)``: position, velocity and turn rate. The
position and velocity move by the turn matrix ``A(omega)`` of the paper plus the noise
gain ``B`` times ``u_t``; the turn rate is ``omega_t = a / ||v_{t-1}|| + u_omega``. A
sensor at ``r`` observes ``y_t = h(x_t) + v_t`` with ``h = (RSS in dB, bearing in rad)``.

Two set-ups (``notes/paper-protocol.md``): ``"paper"`` (the text: noise variances
``1e-2`` and ``1e-4``, mixture measurement noise, ``A(omega_{t-1})``) and ``"code"``
(what the published code ran: those numbers used as standard deviations, one Gaussian
measurement noise, and the fresh ``omega_t`` moving the target from ``t-1`` to ``t``).

The model functions (:func:`turn_matrix`, :func:`noise_gain`,
:func:`tracking_transition`, :func:`measurement_function`, :func:`wrap_angle`,
:meth:`TrackingParams.measurement_noise_log_prob`) are pure, batched over any leading
shape and differentiable, so that known-model filter components can reuse them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDict

__all__ = [
    "VARIANTS",
    "TrackingParams",
    "initial_state",
    "invert_observations",
    "measurement_function",
    "noise_gain",
    "simulate_tracking",
    "tracking_params",
    "tracking_transition",
    "turn_matrix",
    "turn_move",
    "wrap_angle",
]

VARIANTS = ("paper", "code")
STAGES = ("pretrain", "online")

_CODE_MEASUREMENT_STD = math.sqrt((0.7 * 0.4) ** 2 + (0.3 * 0.25) ** 2)
_LOG_2PI = math.log(2.0 * math.pi)
# Below this |omega * Ts| the turn-matrix coefficients use their Taylor series.
_SERIES_THRESHOLD = 1e-3


def _check_pair(name: str, value: tuple[float, float]) -> None:
    if len(value) != 2 or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in value):
        raise ValueError(f"{name}: expected a pair of finite floats, got {value!r}")


@dataclass(frozen=True)
class TrackingParams:
    """Parameters of the maneuvering-target tracking model.

    Attributes:
        a: maneuvering acceleration; ``a > 0`` turns counter-clockwise, ``a < 0`` clockwise
            (``+5`` in pre-training, ``-5`` online).
        variant: ``"paper"`` or ``"code"`` (see the module docstring).
        sampling_period: ``Ts`` in seconds.
        p0: the reference power ``P0`` of the received-signal-strength measurement.
        beta: the path-loss exponent.
        sensor: the sensor position ``r``.
        initial_position: ``(x1, x2)`` at ``t = 0``.
        initial_velocity: ``(v1, v2)`` at ``t = 0`` (must be non-zero).

    >>> p = TrackingParams()
    >>> p.velocity_noise_std, p.turn_noise_std, round(p.measurement_noise_std, 4)
    (0.01, 0.0001, 0.2899)
    >>> q = TrackingParams(a=-5.0, variant="paper")
    >>> q.velocity_noise_std, q.turn_noise_std, q.measurement_mixture_weights, q.measurement_mixture_stds
    (0.1, 0.01, (0.7, 0.3), (2.0, 5.0))
    >>> TrackingParams(variant="other")
    Traceback (most recent call last):
        ...
    ValueError: variant: expected one of ('paper', 'code'), got 'other'
    """

    a: float = 5.0
    variant: str = "code"
    sampling_period: float = 5.0
    p0: float = 1.0
    beta: float = 2.0
    sensor: tuple[float, float] = (2.0, 2.0)
    initial_position: tuple[float, float] = (0.0, 0.0)
    initial_velocity: tuple[float, float] = (55.0 / math.sqrt(2.0), 55.0 / math.sqrt(2.0))

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ValueError(f"variant: expected one of {VARIANTS}, got {self.variant!r}")
        if not math.isfinite(self.a):
            raise ValueError(f"a: expected a finite float, got {self.a!r}")
        if not (math.isfinite(self.sampling_period) and self.sampling_period > 0):
            raise ValueError(f"sampling_period: expected a positive float, got {self.sampling_period!r}")
        if not (math.isfinite(self.p0) and self.p0 > 0):
            raise ValueError(f"p0: expected a positive float, got {self.p0!r}")
        if not math.isfinite(self.beta):
            raise ValueError(f"beta: expected a finite float, got {self.beta!r}")
        _check_pair("sensor", self.sensor)
        _check_pair("initial_position", self.initial_position)
        _check_pair("initial_velocity", self.initial_velocity)
        if math.hypot(*self.initial_velocity) == 0.0:
            raise ValueError(f"initial_velocity: expected a non-zero velocity, got {self.initial_velocity!r}")

    @property
    def velocity_noise_std(self) -> float:
        """Standard deviation of each coordinate of ``u_t`` (paper ``sqrt(1e-2)``, code ``0.01``)."""
        return 0.1 if self.variant == "paper" else 0.01

    @property
    def turn_noise_std(self) -> float:
        """Standard deviation of ``u_omega`` (paper ``sqrt(1e-4)``, code ``1e-4``)."""
        return 0.01 if self.variant == "paper" else 1e-4

    @property
    def measurement_mixture_weights(self) -> tuple[float, ...]:
        """Weights of the Gaussian components of the measurement noise ``v_t``."""
        return (0.7, 0.3) if self.variant == "paper" else (1.0,)

    @property
    def measurement_mixture_stds(self) -> tuple[float, ...]:
        """Per-coordinate standard deviations of the components of ``v_t``.

        Paper: ``0.7 N(0, 4 I) + 0.3 N(0, 25 I)``, so ``(2, 5)``. Code: one Gaussian, the
        law of ``0.7 * 0.4 e1 + 0.3 * 0.25 e2`` with ``e1, e2 ~ N(0, I)``, so
        ``sqrt(0.28**2 + 0.075**2)`` (about ``0.29``).
        """
        return (2.0, 5.0) if self.variant == "paper" else (_CODE_MEASUREMENT_STD,)

    @property
    def measurement_noise_std(self) -> float:
        """Marginal standard deviation of each coordinate of ``v_t`` (paper ``sqrt(0.7 * 4 + 0.3 * 25)``)."""
        var = sum(w * s**2 for w, s in zip(self.measurement_mixture_weights, self.measurement_mixture_stds))
        return math.sqrt(var)

    def measurement_noise_log_prob(self, residual: torch.Tensor) -> torch.Tensor:
        """Log density of the measurement noise at ``residual = y - h(x)``.

        Sums over the two coordinates; for the ``"paper"`` mixture (one component per
        time step for the 2-vector) it is a logsumexp over the components. The bearing
        coordinate is used as given: wrap it with :func:`wrap_angle` first if needed.

        Args:
            residual: ``(..., 2)``.

        Returns:
            ``(...)``.

        >>> p = TrackingParams(variant="paper")
        >>> round(p.measurement_noise_log_prob(torch.zeros(2)).item(), 4)
        -3.5145
        """
        if not isinstance(residual, torch.Tensor) or residual.dim() < 1 or residual.shape[-1] != 2:
            shape = tuple(residual.shape) if isinstance(residual, torch.Tensor) else type(residual).__name__
            raise ValueError(f"residual: expected shape (..., 2), got {shape}")
        sq = (residual**2).sum(-1)
        terms = [
            math.log(w) - _LOG_2PI - 2.0 * math.log(s) - 0.5 * sq / s**2
            for w, s in zip(self.measurement_mixture_weights, self.measurement_mixture_stds)
        ]
        if len(terms) == 1:
            return terms[0]
        return torch.logsumexp(torch.stack(terms, dim=-1), dim=-1)

    def sample_measurement_noise(
        self,
        shape: tuple[int, ...] | torch.Size,
        generator: torch.Generator | None = None,
        dtype: torch.dtype = torch.float32,
        device: torch.device | str | None = None,
    ) -> torch.Tensor:
        """Draw measurement noise ``v`` of shape ``(*shape, 2)``.

        Draws ``e ~ N(0, I)`` of shape ``(*shape, 2)`` first, then (paper variant only)
        one uniform per ``shape`` entry choosing the mixture component shared by the two
        coordinates.

        >>> TrackingParams().sample_measurement_noise((3, 4)).shape
        torch.Size([3, 4, 2])
        """
        shape = tuple(shape)
        eps = torch.randn(*shape, 2, generator=generator, dtype=dtype, device=device)
        stds = self.measurement_mixture_stds
        if len(stds) == 1:
            return stds[0] * eps
        u = torch.rand(*shape, generator=generator, dtype=dtype, device=device)
        first = u < self.measurement_mixture_weights[0]
        std = torch.where(first, torch.full_like(u, stds[0]), torch.full_like(u, stds[1]))
        return std[..., None] * eps


def tracking_params(
    stage: str = "online", variant: str = "code", pretrain_turn: float = 5.0, online_turn: float = -5.0
) -> TrackingParams:
    """The experiment's parameters: ``a = pretrain_turn`` (``+5``) for ``"pretrain"``,
    ``a = online_turn`` (``-5``, the paper's shift) for ``"online"``.

    Args:
        stage: ``"pretrain"`` or ``"online"``.
        variant: ``"code"`` or ``"paper"`` (the released code's constants or the paper's).
        pretrain_turn: the turn constant ``a`` of the pre-training stage.
        online_turn: the turn constant ``a`` of the online stage.

    >>> tracking_params("pretrain").a, tracking_params("online", "paper").a
    (5.0, -5.0)
    >>> tracking_params("online", online_turn=2.5).a
    2.5
    """
    if stage not in STAGES:
        raise ValueError(f"stage: expected one of {STAGES}, got {stage!r}")
    return TrackingParams(a=pretrain_turn if stage == "pretrain" else online_turn, variant=variant)


def turn_matrix(omega: torch.Tensor, sampling_period: float) -> torch.Tensor:
    """The paper's turn matrix ``A(omega)``, batched over the shape of ``omega``.

    With ``s = sin(omega Ts) / omega``, ``c = (1 - cos(omega Ts)) / omega``::

        [[1, 0,  s,           -c          ],
         [0, 1, -c,            s          ],
         [0, 0,  cos(omega Ts), -sin(omega Ts)],
         [0, 0,  sin(omega Ts),  cos(omega Ts)]]

    The sign of entry ``(1, 2)`` (``-c``) is as printed in the paper and as run by the
    published code; the usual coordinated-turn model has ``+c`` there. Velocities rotate
    by ``omega Ts`` either way; with ``-c`` the positions trace a closed, slightly
    elliptical orbit rather than exactly integrating the velocity.

    ``c`` is computed as ``2 sin^2(omega Ts / 2) / omega`` (no cancellation), and for
    ``|omega Ts| < 1e-3`` both ``s`` and ``c`` use their Taylor series, so ``omega = 0``
    gives the constant-velocity matrix with finite values and gradients.

    Args:
        omega: turn rates, any shape ``(...)``.
        sampling_period: ``Ts``.

    Returns:
        ``(..., 4, 4)``.

    >>> turn_matrix(torch.tensor(0.0), 5.0)
    tensor([[1., 0., 5., -0.],
            [0., 1., -0., 5.],
            [0., 0., 1., -0.],
            [0., 0., 0., 1.]])
    >>> turn_matrix(torch.zeros(3, 2), 5.0).shape
    torch.Size([3, 2, 4, 4])
    """
    s, c, cos, sin = _turn_coefficients(omega, sampling_period)
    one, zero = torch.ones_like(omega), torch.zeros_like(omega)
    rows = [
        torch.stack([one, zero, s, -c], dim=-1),
        torch.stack([zero, one, -c, s], dim=-1),
        torch.stack([zero, zero, cos, -sin], dim=-1),
        torch.stack([zero, zero, sin, cos], dim=-1),
    ]
    return torch.stack(rows, dim=-2)


def turn_move(omega: torch.Tensor, pos_vel: torch.Tensor, sampling_period: float) -> torch.Tensor:
    """``A(omega) @ pos_vel`` without forming the matrices: elementwise, for many particles.

    Equal to ``(turn_matrix(omega, Ts) @ pos_vel[..., None]).squeeze(-1)`` (same
    coefficients, same series near ``omega = 0``), at a fraction of the cost when
    ``omega`` has one entry per particle.

    Args:
        omega: turn rates ``(...)``.
        pos_vel: ``[x1, x2, v1, v2]``, ``(..., 4)`` (leading shapes broadcast).
        sampling_period: ``Ts``.

    Returns:
        ``(..., 4)``.

    >>> omega, pos_vel = torch.tensor([0.0, 0.1]), torch.tensor([[1.0, 2.0, 3.0, 4.0]] * 2)
    >>> direct = (turn_matrix(omega, 5.0) @ pos_vel[..., None]).squeeze(-1)
    >>> torch.allclose(turn_move(omega, pos_vel, 5.0), direct)
    True
    """
    if not isinstance(pos_vel, torch.Tensor) or pos_vel.dim() < 1 or pos_vel.shape[-1] != 4:
        raise ValueError(f"pos_vel: expected shape (..., 4), got {_shape(pos_vel)}")
    s, c, cos, sin = _turn_coefficients(omega, sampling_period)
    x1, x2, v1, v2 = pos_vel.unbind(-1)
    return torch.stack(
        [x1 + s * v1 - c * v2, x2 - c * v1 + s * v2, cos * v1 - sin * v2, sin * v1 + cos * v2], dim=-1
    )


def _turn_coefficients(
    omega: torch.Tensor, sampling_period: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """``s``, ``c``, ``cos(omega Ts)`` and ``sin(omega Ts)`` of :func:`turn_matrix`."""
    if not isinstance(omega, torch.Tensor) or not omega.is_floating_point():
        raise ValueError(f"omega: expected a floating-point tensor, got {type(omega).__name__}")
    ts = float(sampling_period)
    x = omega * ts
    small = x.abs() < _SERIES_THRESHOLD
    w_safe = torch.where(small, torch.ones_like(omega), omega)
    x_safe = w_safe * ts
    s_direct = torch.sin(x_safe) / w_safe
    c_direct = 2.0 * torch.sin(0.5 * x_safe) ** 2 / w_safe
    x2 = x * x
    s_series = ts * (1.0 - x2 / 6.0 * (1.0 - x2 / 20.0))
    c_series = ts * 0.5 * x * (1.0 - x2 / 12.0 * (1.0 - x2 / 30.0))
    s = torch.where(small, s_series, s_direct)
    c = torch.where(small, c_series, c_direct)
    return s, c, torch.cos(x), torch.sin(x)


def noise_gain(
    sampling_period: float,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """The noise gain ``B`` (4 x 2) mapping ``u_t`` into position and velocity.

    >>> noise_gain(5.0)
    tensor([[12.5000,  0.0000],
            [ 0.0000, 12.5000],
            [ 5.0000,  0.0000],
            [ 0.0000,  5.0000]])
    """
    ts = float(sampling_period)
    half = ts**2 / 2.0
    return torch.tensor([[half, 0.0], [0.0, half], [ts, 0.0], [0.0, ts]], dtype=dtype, device=device)


def tracking_transition(
    state: torch.Tensor,
    velocity_noise: torch.Tensor,
    turn_noise: torch.Tensor,
    params: TrackingParams,
    a: torch.Tensor | None = None,
) -> torch.Tensor:
    """One transition ``x_{t-1} -> x_t`` of the tracking model.

    ``omega_t = a / ||v_{t-1}|| + turn_noise`` and
    ``[x1, x2, v1, v2]_t = A(omega') [x1, x2, v1, v2]_{t-1} + B velocity_noise`` with
    ``omega' = omega_{t-1}`` (``"paper"``: the previous state's turn rate) or
    ``omega' = omega_t`` (``"code"``: the fresh one). The speed ``||v_{t-1}||`` must be
    non-zero.

    Args:
        state: ``x_{t-1}``, ``(..., 5)``.
        velocity_noise: ``u_t``, already scaled (std ``params.velocity_noise_std``), ``(..., 2)``.
        turn_noise: ``u_omega``, already scaled (std ``params.turn_noise_std``), ``(...)``.
        params: the model.
        a: the turn constant as a tensor broadcasting against the leading shape (a learned
            one, with gradient); ``None`` uses ``params.a``.

    Returns:
        ``x_t``, ``(..., 5)`` (leading shapes broadcast).

    >>> p = TrackingParams(a=5.0)
    >>> x0 = initial_state(p, 2, dtype=torch.float64)
    >>> x1 = tracking_transition(x0, torch.zeros(2, 2, dtype=torch.float64),
    ...                          torch.zeros(2, dtype=torch.float64), p)
    >>> round(torch.linalg.vector_norm(x1[0, 2:4]).item(), 10)   # a turn keeps the speed
    55.0
    """
    if not isinstance(params, TrackingParams):
        raise ValueError(f"params: expected TrackingParams, got {type(params).__name__}")
    if not _has_last_dim(state, 5):
        raise ValueError(f"state: expected shape (..., 5), got {_shape(state)}")
    if not _has_last_dim(velocity_noise, 2):
        raise ValueError(f"velocity_noise: expected shape (..., 2), got {_shape(velocity_noise)}")
    if not isinstance(turn_noise, torch.Tensor):
        raise ValueError(f"turn_noise: expected a tensor of shape (...), got {_shape(turn_noise)}")
    try:
        torch.broadcast_shapes(state.shape[:-1], velocity_noise.shape[:-1], turn_noise.shape)
    except RuntimeError as err:
        raise ValueError(
            f"state, velocity_noise, turn_noise: expected broadcastable leading shapes, got "
            f"{tuple(state.shape)}, {tuple(velocity_noise.shape)}, {tuple(turn_noise.shape)}"
        ) from err
    ts = params.sampling_period
    pos_vel = state[..., :4]
    speed = torch.linalg.vector_norm(state[..., 2:4], dim=-1)
    omega_new = (params.a if a is None else a) / speed + turn_noise
    omega_move = state[..., 4] if params.variant == "paper" else omega_new
    moved = turn_move(omega_move, pos_vel, ts)
    gain = noise_gain(ts, dtype=state.dtype, device=state.device)
    pos_vel_new = moved + velocity_noise @ gain.T
    omega_new = omega_new.expand(pos_vel_new.shape[:-1])
    return torch.cat([pos_vel_new, omega_new[..., None]], dim=-1)


def _has_last_dim(value: object, size: int) -> bool:
    return isinstance(value, torch.Tensor) and value.dim() >= 1 and value.shape[-1] == size


def _shape(value: object) -> object:
    return tuple(value.shape) if isinstance(value, torch.Tensor) else type(value).__name__


def measurement_function(state: torch.Tensor, params: TrackingParams) -> torch.Tensor:
    """The noise-free measurement ``h(x) = (h1, h2)``.

    ``h1 = 10 log10(p0 / ||r - p||**beta)`` (received signal strength in dB) and
    ``h2 = atan2(p2 - r2, p1 - r1)`` (bearing in radians, in ``(-pi, pi]``), with ``p``
    the position ``state[..., :2]`` and ``r`` the sensor. The squared distance is
    clamped at the smallest positive normal number, so ``p = r`` gives a large finite
    ``h1``.

    Args:
        state: ``(..., 5)`` (only the first two entries are used, so ``(..., 2)``
            and ``(..., 4)`` are accepted as well).
        params: the model.

    Returns:
        ``(..., 2)``.

    >>> p = TrackingParams()
    >>> measurement_function(torch.tensor([12.0, 2.0, 0.0, 0.0, 0.0]), p)   # 10 m east of r
    tensor([-20.,   0.])
    """
    if not isinstance(params, TrackingParams):
        raise ValueError(f"params: expected TrackingParams, got {type(params).__name__}")
    if not isinstance(state, torch.Tensor) or state.dim() < 1 or state.shape[-1] not in (2, 4, 5):
        raise ValueError(f"state: expected shape (..., 5), got {_shape(state)}")
    diff1 = state[..., 0] - params.sensor[0]
    diff2 = state[..., 1] - params.sensor[1]
    sq = (diff1**2 + diff2**2).clamp_min(torch.finfo(state.dtype).tiny)
    rss = 10.0 * math.log10(params.p0) - 5.0 * params.beta * torch.log10(sq)
    bearing = torch.atan2(diff2, diff1)
    return torch.stack([rss, bearing], dim=-1)


def invert_observations(
    observations: torch.Tensor, params: TrackingParams, first_velocity: torch.Tensor | None = None
) -> torch.Tensor:
    """The memoryless estimate: each observation inverted alone through the sensor's form.

    No dynamics and no filter: the position is the sensor plus the range read from the RSS
    (``10 ** ((10 log10 p0 - h1) / (10 beta))``) in the direction of the bearing; the
    velocity is the chord from the previous inverted position (``first_velocity``, zero by
    default, at the first step); the turn rate is 0. It is the yardstick of a filter that
    knows the sensor: a filter earns its dynamics only below it.

    Args:
        observations: ``(..., T, 2)`` (RSS in dB, bearing in radians).
        params: the model whose sensor constants are inverted.
        first_velocity: ``(..., 2)`` or ``(2,)``, the velocity given at the first step.

    Returns:
        ``(..., T, 5)`` states.

    >>> p = TrackingParams()
    >>> x = torch.tensor([[12.0, 2.0, 0.0, 0.0, 0.0], [2.0, 17.0, 0.0, 0.0, 0.0]])
    >>> invert_observations(measurement_function(x, p), p).round(decimals=3)
    tensor([[12.,  2.,  0.,  0.,  0.],
            [ 2., 17., -2.,  3.,  0.]])
    """
    if not isinstance(params, TrackingParams):
        raise ValueError(f"params: expected TrackingParams, got {type(params).__name__}")
    if not isinstance(observations, torch.Tensor) or observations.dim() < 2 or observations.shape[-1] != 2:
        raise ValueError(f"observations: expected shape (..., T, 2), got {_shape(observations)}")
    log10_range = (10.0 * math.log10(params.p0) - observations[..., 0]) / (10.0 * params.beta)
    distance = torch.pow(10.0, log10_range)
    bearing = observations[..., 1]
    sensor = observations.new_tensor(params.sensor)
    position = sensor + distance.unsqueeze(-1) * torch.stack([bearing.cos(), bearing.sin()], -1)
    first = position.new_zeros(position[..., :1, :].shape)
    if first_velocity is not None:
        first = first + first_velocity.to(position).unsqueeze(-2)
    velocity = torch.cat([first, torch.diff(position, dim=-2) / params.sampling_period], -2)
    return torch.cat([position, velocity, torch.zeros_like(position[..., :1])], -1)


def wrap_angle(angle: torch.Tensor) -> torch.Tensor:
    """Wrap angles (radians) to ``(-pi, pi]``.

    >>> wrap_angle(torch.tensor([3 * math.pi / 2, -math.pi, math.pi, 0.5]))
    tensor([-1.5708,  3.1416,  3.1416,  0.5000])
    """
    if not isinstance(angle, torch.Tensor) or not angle.is_floating_point():
        raise ValueError(f"angle: expected a floating-point tensor, got {_shape(angle)}")
    wrapped = math.pi - torch.remainder(math.pi - angle, 2.0 * math.pi)
    # remainder may round up to 2 pi for arguments just below a multiple of 2 pi.
    wrapped = torch.where(wrapped <= -math.pi, wrapped + 2.0 * math.pi, wrapped)
    # Angles already in range are returned unchanged (no rounding through pi - (pi - x)).
    inside = (angle > -math.pi) & (angle <= math.pi)
    return torch.where(inside, angle, wrapped)


def initial_state(
    params: TrackingParams,
    batch_size: int,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """The deterministic initial state ``x_0``, repeated: ``(B, 5)``.

    Position and velocity from ``params``; ``omega_0 = a / ||v_0||``.

    >>> x0 = initial_state(TrackingParams(a=5.5), 2, dtype=torch.float64)
    >>> x0.shape, round(x0[0, 4].item(), 12)
    (torch.Size([2, 5]), 0.1)
    """
    if not isinstance(params, TrackingParams):
        raise ValueError(f"params: expected TrackingParams, got {type(params).__name__}")
    if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
        raise ValueError(f"batch_size: expected a positive int, got {batch_size!r}")
    omega0 = params.a / math.hypot(*params.initial_velocity)
    values = [*params.initial_position, *params.initial_velocity, omega0]
    row = torch.tensor(values, dtype=dtype, device=device)
    return row.expand(batch_size, 5).clone()


def simulate_tracking(
    params: TrackingParams,
    batch_size: int,
    num_steps: int,
    generator: torch.Generator | None = None,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> TensorDict:
    """Simulate ``batch_size`` independent target trajectories from :func:`initial_state`.

    The simulation runs in float64 and is cast to ``dtype`` at the end (positions reach
    about ``1e3``). All noise is drawn in float64 from ``generator`` in this order:
    velocity noise ``(B, T, 2)``, turn noise ``(B, T)``, then measurement noise
    (:meth:`TrackingParams.sample_measurement_noise` with shape ``(B, T)``); so a seed
    reproduces the data exactly, and float32 and float64 data from one seed agree up to
    rounding. The bearing is left as ``atan2`` gives it (in ``(-pi, pi]``), as in the
    published simulator.

    The experiment uses 500 trajectories of 50 steps with ``a = +5`` for pre-training and
    one trajectory of 5,000 steps with ``a = -5`` online (:func:`tracking_params`).

    Args:
        params: the model.
        batch_size: number of trajectories ``B``.
        num_steps: number of steps ``T``.
        generator: source of randomness (``None``: the global one); it must live on ``device``.
        dtype: dtype of the returned tensors.
        device: device of the returned tensors.

    Returns:
        A TensorDict of batch size ``[B, T]`` with ``"state"`` ``(B, T, 5)`` holding
        ``x_1..x_T`` and ``"observation"`` ``(B, T, 2)`` holding ``y_1..y_T``.

    >>> td = simulate_tracking(tracking_params("pretrain"), 3, 50, generator=torch.Generator().manual_seed(0))
    >>> td.batch_size, td["state"].dtype
    (torch.Size([3, 50]), torch.float32)
    """
    if not isinstance(params, TrackingParams):
        raise ValueError(f"params: expected TrackingParams, got {type(params).__name__}")
    for name, value in (("batch_size", batch_size), ("num_steps", num_steps)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{name}: expected a positive int, got {value!r}")
    kw = {"dtype": torch.float64, "device": device}
    shape = (batch_size, num_steps)
    velocity_noise = params.velocity_noise_std * torch.randn(*shape, 2, generator=generator, **kw)
    turn_noise = params.turn_noise_std * torch.randn(*shape, generator=generator, **kw)
    meas_noise = params.sample_measurement_noise((batch_size, num_steps), generator=generator, **kw)
    x = initial_state(params, batch_size, **kw)
    states = []
    for t in range(num_steps):
        x = tracking_transition(x, velocity_noise[:, t], turn_noise[:, t], params)
        states.append(x)
    state = torch.stack(states, dim=1)
    observation = measurement_function(state, params) + meas_noise
    return TensorDict(
        {"state": state.to(dtype), "observation": observation.to(dtype)},
        batch_size=[batch_size, num_steps],
        device=device,
    )
