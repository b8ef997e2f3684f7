"""Shared pieces of the objectives: running the filter on a window and
summarising its outputs."""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase

from oldpf_td.modules.filter import ParticleFilter
from oldpf_td.modules.particle_state import particles_at

__all__ = ["carried_particles", "run_window", "window_diagnostics"]


def carried_particles(
    tensordict: TensorDictBase, particles: TensorDictBase | None, key
) -> TensorDictBase | None:
    """The cloud a loss starts the window ``tensordict`` from: the keyed state of its first step
    under ``key`` (:mod:`~oldpf_td.modules.particle_state`), or ``particles`` (batch ``[B, N]``),
    or ``None`` (the prior) where there is neither.

    Raises:
        ValueError: both given (the loss would have to pick one silently).
    """
    if key not in tensordict.keys(include_nested=True):
        return particles
    if particles is not None:
        raise ValueError(f"particles given twice: as an argument and under {key!r} in the window; pass one")
    return particles_at(tensordict, 0, key)


def run_window(
    particle_filter: ParticleFilter,
    tensordict: TensorDictBase,
    observation_key,
    particles: TensorDictBase | None,
    labels: torch.Tensor | None = None,
    generator: torch.Generator | None = None,
) -> tuple[TensorDict, TensorDictBase]:
    """Run ``particle_filter`` on the observations of ``tensordict`` (batch ``[B, L]``),
    conditioning its cloud on ``labels`` where given, drawing from ``generator`` (``None``:
    torch's default generator; see :class:`ParticleFilter`)."""
    window = particle_filter.observation_window(tensordict, observation_key)
    return particle_filter.filter(window, particles, labels=labels, generator=generator)


def window_diagnostics(outputs: TensorDictBase) -> dict[str, torch.Tensor]:
    """Detached scalar summaries of a window's filter outputs."""
    return {
        "ess_mean": outputs.get("ess").detach().mean(),
        "resampling_rate": outputs.get("resampled").float().mean(),
        "degenerate_steps": outputs.get("degenerate").sum(),
    }
