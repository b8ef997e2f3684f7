"""The particle state as a key of the data, the way torchrl carries recurrent state.

A filter's particle cloud is a TensorDict with ``"x"`` (the particles, ``(..., N, d_x)``) and
``"log_weight"`` (their normalised log-weights, ``(..., N)``), and any further per-particle
entries a gradient mode carries (the recursive score's). It has two shapes:

- **keyed**, inside a window or a rollout of batch ``[B, L]``: under ``"particles"`` the cloud
  each step starts from, under ``("next", "particles")`` the cloud after each step, each a
  TensorDict of the window's batch ``[B, L]`` with ``"x"`` ``(B, L, N, d_x)`` and
  ``"log_weight"`` ``(B, L, N)``. This is how torchrl's ``LSTMModule`` holds its hidden state and
  how an env rollout records it (:class:`~oldpf_td.envs.ParticleFilterPolicy`): a collected
  batch is a window the filter can rerun as it is. A filter reads only the first step's
  ``"particles"`` (so :func:`with_particles` writes one cloud as a view over the window, no
  copy) and writes every step's ``("next", "particles")``.
- **standalone**, one cloud of batch ``[B, N]``: what
  :meth:`~oldpf_td.modules.filter.ParticleFilter.init_particles` draws and
  :meth:`~oldpf_td.modules.filter.ParticleFilter.filter` takes and returns. :func:`particles_at`
  reads one step of a keyed state in that shape.

>>> import torch
>>> from tensordict import TensorDict
>>> cloud = TensorDict({"x": torch.randn(2, 5, 3), "log_weight": torch.full((2, 5), -5.0)}, [2, 5])
>>> window = with_particles(TensorDict({"observation": torch.randn(2, 4, 1)}, [2, 4]), cloud)
>>> window["particles", "x"].shape, particles_at(window).batch_size
(torch.Size([2, 4, 5, 3]), torch.Size([2, 5]))
>>> bool((particles_at(window, 3)["x"] == cloud["x"]).all())
True
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase

__all__ = ["NEXT_PARTICLES_KEY", "PARTICLES_KEY", "carrying", "next_key", "particles_at", "with_particles"]

NestedKey = str | tuple[str, ...]

#: Where a window or rollout holds the cloud each step starts from.
PARTICLES_KEY = "particles"
#: Where it holds the cloud after each step.
NEXT_PARTICLES_KEY = ("next", PARTICLES_KEY)


def next_key(key: NestedKey) -> tuple[str, ...]:
    """``key`` under ``"next"`` (``"particles"`` -> ``("next", "particles")``)."""
    return ("next", *key) if isinstance(key, tuple) else ("next", key)


def _checked_cloud(particles: TensorDictBase, where: str) -> int:
    """The particles' count ``N`` of a standalone cloud (batch ``[B, N]``), checked."""
    if not isinstance(particles, TensorDictBase) or particles.batch_dims != 2:
        got = (
            list(particles.batch_size) if isinstance(particles, TensorDictBase) else type(particles).__name__
        )
        raise ValueError(f"{where}: expected a particle TensorDict of batch size [B, N], got {got}")
    if "log_weight" not in particles.keys() or "x" not in particles.keys():
        raise KeyError(f"{where}: missing key 'x' or 'log_weight' (expected both)")
    return particles.batch_size[1]


def with_particles(
    tensordict: TensorDictBase, particles: TensorDictBase | None, key: NestedKey = PARTICLES_KEY
) -> TensorDictBase:
    """Set ``particles`` as the cloud the window ``tensordict`` starts from, under ``key``.

    Every step's row holds the same cloud, as an expanded view (no copy): the filter reads the
    first. ``tensordict`` is changed in place and returned. ``particles=None`` (no cloud yet:
    the filter draws from its prior) returns ``tensordict`` as it is, so a loop reads
    ``loss(with_particles(window, particles))`` from its first window on.

    Args:
        tensordict: a window of batch ``[B, L]``.
        particles: a standalone cloud of batch ``[B, N]``, for the same ``B``, or ``None``.
        key: where the window holds the state (a filter's ``particles`` key).

    Raises:
        ValueError: a window that is not ``[B, L]``, or a cloud of another ``B`` or not ``[B, N]``.
    """
    if particles is None:
        return tensordict
    _checked_cloud(particles, "particles")
    if tensordict.batch_dims != 2:
        raise ValueError(f"window: expected batch size [B, L], got {list(tensordict.batch_size)}")
    batch, length = tensordict.batch_size
    if particles.batch_size[0] != batch:
        raise ValueError(
            f"particles: expected batch size [{batch}, N] for a window of batch [{batch}, {length}], "
            f"got {list(particles.batch_size)}"
        )
    rows = particles.apply(
        lambda value: value.unsqueeze(1).expand(batch, length, *value.shape[1:]),
        batch_size=[batch, length],
    )
    tensordict.set(key, rows)
    return tensordict


def carrying(tensordict: TensorDictBase, particles: TensorDictBase | None) -> TensorDictBase:
    """A shallow copy of the window ``tensordict`` holding ``particles`` as its keyed state (see
    :func:`with_particles`), leaving ``tensordict`` as it was; ``tensordict`` itself where
    ``particles`` is ``None``. What the online loop passes its loss."""
    return tensordict if particles is None else with_particles(tensordict.copy(), particles)


def particles_at(tensordict: TensorDictBase, step: int = 0, key: NestedKey = PARTICLES_KEY) -> TensorDict:
    """The keyed cloud of step ``step`` of ``tensordict`` as a standalone cloud, batch ``[B, N]``.

    Args:
        tensordict: a window or rollout of batch ``[B, L]`` holding a keyed state under ``key``
            (or one step of it, batch ``[B]``, with ``step`` ignored).
        step: the step (negative counts from the end: ``-1`` with ``key=("next", "particles")``
            is the cloud after the window, the one to carry on).
        key: ``"particles"`` (the cloud each step starts from) or ``("next", "particles")`` (the
            cloud after it).

    Returns:
        The cloud's entries at that step, contiguous (a step of a stacked state is strided, and
        strided operands can round differently in the filter's matrix products).

    Raises:
        KeyError: no state under ``key``.
    """
    if key not in tensordict.keys(include_nested=True):
        raise KeyError(f"no particle state under {key!r} (expected a TensorDict with 'x' and 'log_weight')")
    state = tensordict.get(key)
    row = state[:, step] if state.batch_dims == 2 else state
    if "log_weight" not in row.keys():
        raise KeyError(f"{key!r}: missing key 'log_weight'")
    batch_size = row.get("log_weight").shape
    return row.apply(torch.Tensor.contiguous, batch_size=batch_size)
