"""Multivariate linear Gaussian state-space model (LGSSM): parameters and simulator.

The model of the paper's first experiment is::

    x_0 ~ N(m0, P0),    x_t = A x_{t-1} + w_t,  w_t ~ N(0, Q),    y_t = C x_t + v_t,  v_t ~ N(0, R).

:func:`lgssm_params` builds the parameters of the two stages (``"pretrain"``,
``"online"``) in the two set-ups of the project (``"paper"``: the paper's text;
``"code"``: what the published code ran, which produced the paper's numbers; see
``notes/paper-protocol.md``). :func:`simulate_lgssm` draws trajectories as a
:class:`~tensordict.TensorDict` of batch size ``[B, T]``.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict

from oldpf_td.modules.linear_gaussian import LGSSMParams

__all__ = [
    "STAGES",
    "VARIANTS",
    "lgssm_params",
    "simulate_lgssm",
    "simulate_lgssm_with_initial",
]

STAGES = ("pretrain", "online")
VARIANTS = ("paper", "code")


def lgssm_params(
    d: int,
    stage: str = "online",
    variant: str = "code",
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> LGSSMParams:
    """The LGSSM parameters of the paper's experiment, for one stage and one set-up.

    With ``dx = dy = d``:

    - ``A(i, j) = 0.42 ** (|i - j| + 1)`` for ``"pretrain"``, ``0.2 ** (|i - j| + 1)``
      for ``"online"`` (both variants); ``Q = I``.
    - ``C = theta2``: ``"paper"``: ``0.5 I`` pre-training, ``10 I`` online;
      ``"code"``: ``10 I`` in both stages.
    - ``R``: ``"paper"``: ``0.1 I``. ``"code"``: ``0.1 ** 0.5 * I`` (about ``0.316 I``):
      the published code passes ``sqrt(0.1) I`` where a covariance is expected, so
      the observation noise it simulates has covariance ``sqrt(0.1) I``.
    - ``x_0``: ``"pretrain"``: ``N(0, I)`` in both variants; ``"online"``:
      ``"paper"`` ``N(0, I)``, ``"code"`` ``N(3 * 1, 2 * 1 1^T + I)``.

    Args:
        d: the state and observation dimension (positive).
        stage: ``"pretrain"`` or ``"online"``.
        variant: ``"paper"`` or ``"code"``.
        dtype: floating dtype of the tensors.
        device: device of the tensors.

    Returns:
        The :class:`LGSSMParams`.

    Raises:
        ValueError: on a non-positive ``d`` or an unknown ``stage`` or ``variant``.

    >>> p = lgssm_params(2, stage="pretrain", variant="paper")
    >>> p.transition
    tensor([[0.4200, 0.1764],
            [0.1764, 0.4200]])
    >>> p.emission.diagonal().tolist(), p.emission_cov.diagonal().tolist()
    ([0.5, 0.5], [0.10000000149011612, 0.10000000149011612])
    >>> q = lgssm_params(2, stage="online", variant="code", dtype=torch.float64)
    >>> q.initial_mean.tolist(), q.initial_cov.tolist()
    ([3.0, 3.0], [[3.0, 2.0], [2.0, 3.0]])
    >>> lgssm_params(2, stage="test")
    Traceback (most recent call last):
        ...
    ValueError: stage: expected one of ('pretrain', 'online'), got 'test'
    """
    if isinstance(d, bool) or not isinstance(d, int) or d < 1:
        raise ValueError(f"d: expected a positive int, got {d!r}")
    if stage not in STAGES:
        raise ValueError(f"stage: expected one of {STAGES}, got {stage!r}")
    if variant not in VARIANTS:
        raise ValueError(f"variant: expected one of {VARIANTS}, got {variant!r}")
    kw = {"dtype": dtype, "device": device}
    idx = torch.arange(d, device=device)
    lag = (idx[:, None] - idx[None, :]).abs().to(dtype)
    base = 0.42 if stage == "pretrain" else 0.2
    transition = torch.tensor(base, **kw) ** (lag + 1)
    eye = torch.eye(d, **kw)
    theta2 = 0.5 if (variant == "paper" and stage == "pretrain") else 10.0
    obs_var = 0.1 if variant == "paper" else 0.1**0.5
    if variant == "code" and stage == "online":
        initial_mean = torch.full((d,), 3.0, **kw)
        initial_cov = 2.0 * torch.ones(d, d, **kw) + eye
    else:
        initial_mean = torch.zeros(d, **kw)
        initial_cov = eye.clone()
    return LGSSMParams(
        transition=transition,
        transition_cov=eye.clone(),
        emission=theta2 * eye,
        emission_cov=obs_var * eye,
        initial_mean=initial_mean,
        initial_cov=initial_cov,
    )


def _cholesky(name: str, cov: torch.Tensor) -> torch.Tensor:
    factor, info = torch.linalg.cholesky_ex(cov)
    if int(info) != 0:
        raise ValueError(f"{name}: expected a symmetric positive-definite matrix, got {cov.tolist()}")
    return factor


def _check_count(name: str, value: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name}: expected a positive int, got {value!r}")


def simulate_lgssm_with_initial(
    params: LGSSMParams,
    batch_size: int,
    num_steps: int,
    generator: torch.Generator | None = None,
) -> tuple[TensorDict, torch.Tensor]:
    """Simulate ``batch_size`` independent trajectories and return ``x_0`` too.

    Draws ``x_0 ~ N(m0, P0)``, then for ``t = 1..T``: ``x_t = A x_{t-1} + w_t`` and
    ``y_t = C x_t + v_t``. Correlated noise is drawn through Cholesky factors. All
    randomness comes from ``generator`` (in the order: ``x_0`` noise ``(B, dx)``,
    process noise ``(B, T, dx)``, observation noise ``(B, T, dy)``), so a seeded
    generator reproduces the data exactly. Tensors have the dtype and device of
    ``params``.

    Args:
        params: the model.
        batch_size: number of trajectories ``B``.
        num_steps: number of steps ``T``.
        generator: source of randomness (``None``: the global one).

    Returns:
        ``(data, x0)``: ``data`` is a TensorDict of batch size ``[B, T]`` with
        ``"state"`` ``(B, T, dx)`` holding ``x_1..x_T`` and ``"observation"``
        ``(B, T, dy)`` holding ``y_1..y_T``; ``x0`` is ``(B, dx)``.

    >>> g = torch.Generator().manual_seed(0)
    >>> data, x0 = simulate_lgssm_with_initial(lgssm_params(3), 4, 5, generator=g)
    >>> data.batch_size, data["state"].shape, data["observation"].shape, x0.shape
    (torch.Size([4, 5]), torch.Size([4, 5, 3]), torch.Size([4, 5, 3]), torch.Size([4, 3]))
    """
    if not isinstance(params, LGSSMParams):
        raise ValueError(f"params: expected LGSSMParams, got {type(params).__name__}")
    _check_count("batch_size", batch_size)
    _check_count("num_steps", num_steps)
    dx, dy = params.state_dim, params.obs_dim
    kw = {"dtype": params.dtype, "device": params.device}
    chol_p0 = _cholesky("initial_cov", params.initial_cov)
    chol_q = _cholesky("transition_cov", params.transition_cov)
    chol_r = _cholesky("emission_cov", params.emission_cov)
    e0 = torch.randn(batch_size, dx, generator=generator, **kw)
    ew = torch.randn(batch_size, num_steps, dx, generator=generator, **kw)
    ev = torch.randn(batch_size, num_steps, dy, generator=generator, **kw)
    x0 = params.initial_mean + e0 @ chol_p0.T
    process_noise = ew @ chol_q.T
    states = []
    x = x0
    for t in range(num_steps):
        x = x @ params.transition.T + process_noise[:, t]
        states.append(x)
    state = torch.stack(states, dim=1)
    observation = state @ params.emission.T + ev @ chol_r.T
    data = TensorDict({"state": state, "observation": observation}, batch_size=[batch_size, num_steps])
    return data, x0


def simulate_lgssm(
    params: LGSSMParams,
    batch_size: int,
    num_steps: int,
    generator: torch.Generator | None = None,
) -> TensorDict:
    """Simulate ``batch_size`` independent trajectories of ``num_steps`` steps.

    Same draws as :func:`simulate_lgssm_with_initial` (same generator state gives
    the same data), without returning ``x_0``.

    Args:
        params: the model.
        batch_size: number of trajectories ``B``.
        num_steps: number of steps ``T``.
        generator: source of randomness (``None``: the global one).

    Returns:
        A TensorDict of batch size ``[B, T]`` with ``"state"`` ``(B, T, dx)``
        (``x_1..x_T``) and ``"observation"`` ``(B, T, dy)`` (``y_1..y_T``).

    >>> td = simulate_lgssm(lgssm_params(2), 3, 10, generator=torch.Generator().manual_seed(1))
    >>> td.batch_size
    torch.Size([3, 10])
    >>> simulate_lgssm(lgssm_params(2), 0, 10)
    Traceback (most recent call last):
        ...
    ValueError: batch_size: expected a positive int, got 0
    """
    data, _ = simulate_lgssm_with_initial(params, batch_size, num_steps, generator=generator)
    return data
