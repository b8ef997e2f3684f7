"""Shared fixtures for the filter, resampling and model tests.

Nothing here is autouse: the existing test modules are unaffected. The helpers are
exposed as fixtures returning plain functions (``tests`` is not a package).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator

import pytest
import torch
from tensordict import TensorDict
from torch import nn

import oldpf_td.experiments.config_schema  # noqa: F401  (registers the configs' schema for the tests' compose)
from oldpf_td.data.lgssm import simulate_lgssm
from oldpf_td.modules.filter import ParticleFilter, build_filter
from oldpf_td.modules.linear_gaussian import LGSSMParams, known_linear_gaussian

F64 = torch.float64


@pytest.fixture(scope="session", autouse=True)
def single_thread() -> Iterator[None]:
    """Run the whole suite on one intra-op thread, restoring the setting afterwards.

    The tensors in these tests are small (at most a few hundred thousand
    elements), so a second thread buys nothing, and on a shared 2-core machine the
    thread pool's synchronisation made the filter runs up to ten times slower.
    """
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


def _lgssm(dx: int, dy: int, seed: int = 0) -> LGSSMParams:
    """A float64 LGSSM with moderate signal-to-noise (dx may differ from dy, dy <= dx).

    ``A = 0.8 I + 0.1 G / sqrt(dx)`` with ``G`` standard normal (spectral radius about
    0.8-0.9: stable), ``Q = 0.5 I``, ``C = 0.8 U`` with ``U`` ``dy`` orthonormal rows (so
    every observed direction is observed equally well and ``C P C^T`` is comparable to
    ``R = I``), ``x_0 ~ N(0, I)``. A typical step keeps half of the bootstrap weights
    (ESS around 0.5 N).
    """
    gen = torch.Generator().manual_seed(seed)
    rotation, _ = torch.linalg.qr(torch.randn(dx, dx, generator=gen, dtype=F64))
    return LGSSMParams(
        transition=0.8 * torch.eye(dx, dtype=F64)
        + 0.1 / math.sqrt(dx) * torch.randn(dx, dx, generator=gen, dtype=F64),
        transition_cov=0.5 * torch.eye(dx, dtype=F64),
        emission=0.8 * rotation[:dy],
        emission_cov=torch.eye(dy, dtype=F64),
        initial_mean=torch.zeros(dx, dtype=F64),
        initial_cov=torch.eye(dx, dtype=F64),
    )


def _observations(params: LGSSMParams, steps: int, seed: int = 1) -> torch.Tensor:
    """One simulated observation sequence, shape ``(1, steps, dy)``."""
    gen = torch.Generator().manual_seed(seed)
    return simulate_lgssm(params, 1, steps, generator=gen)["observation"]


def _window(observation: torch.Tensor, copies: int | None = None) -> TensorDict:
    """A ``[B, L]`` window; ``copies`` repeats a single sequence ``(1, L, dy)`` B times."""
    if copies is not None:
        observation = observation.expand(copies, -1, -1).clone()
    return TensorDict({"observation": observation}, batch_size=observation.shape[:2])


def _true_filter(
    params: LGSSMParams,
    num_particles: int,
    resampler: str = "systematic",
    ess_threshold: float = 1.0,
    proposal: nn.Module | None = None,
) -> ParticleFilter:
    """The particle filter with the true LGSSM, in float64 (``.double()`` also casts any
    default-dtype tensor of a proposal given alongside)."""
    dynamics, measurement, prior = known_linear_gaussian(params)
    pf = build_filter(
        dynamics=dynamics,
        measurement=measurement,
        prior=prior,
        num_particles=num_particles,
        proposal=proposal,
        resampler=resampler,
        ess_threshold=ess_threshold,
    )
    return pf.double()


def _perturb(module: nn.Module, scale: float, generator: torch.Generator | None = None) -> nn.Module:
    """Add ``scale`` times standard normal noise to every learnable parameter, in place.

    Flows and residual MLPs start at the identity (zero last layers); perturbing
    them makes every block non-trivial, so density and gradient checks have power.
    """
    with torch.no_grad():
        for p in module.parameters():
            if p.requires_grad:
                noise = torch.randn(p.shape, generator=generator, dtype=p.dtype)
                p.add_(scale * noise)
    return module


@pytest.fixture
def lgssm() -> Callable[..., LGSSMParams]:
    return _lgssm


@pytest.fixture
def observations() -> Callable[..., torch.Tensor]:
    return _observations


@pytest.fixture
def window() -> Callable[..., TensorDict]:
    return _window


@pytest.fixture
def true_filter() -> Callable[..., ParticleFilter]:
    return _true_filter


@pytest.fixture
def perturb() -> Callable[..., nn.Module]:
    return _perturb
