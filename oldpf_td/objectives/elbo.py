"""The online filtering ELBO of OL-DPF as a torchrl ``LossModule``."""

from __future__ import annotations

from dataclasses import dataclass

from tensordict import TensorDict, TensorDictBase
from torchrl.envs.utils import ExplorationType
from torchrl.objectives import LossModule

from oldpf_td.modules.filter import ParticleFilter
from oldpf_td.objectives.common import run_window, window_diagnostics

__all__ = ["OnlineELBOLoss"]


class OnlineELBOLoss(LossModule):
    """Minus the filtering ELBO of one window (the paper's Eq. (loss)).

    ``loss_elbo = -(1/B) sum_b sum_t log( sum_i w_t^i / sum_j w~_{t-1}^j )``,
    computed by running the filter with gradients over the window from the
    carried particle state. Ground truth is never read.

    With an ensemble of ``E`` independent filters (``ensemble_size``), the mean
    over streams is taken within each member and the members' losses are
    summed, so one optimiser step updates each member as its own run would.

    Args:
        particle_filter: the filter whose parameters are learned.
        ensemble_size: number of independent members ``E`` (``None``: one).

    Returns (from ``forward``):
        A TensorDict (batch ``[]``) with ``loss_elbo``, ``elbo`` (per stream mean,
        detached), ``ess_mean``, ``resampling_rate``, ``degenerate_steps``, the
        window's detached ``estimate`` ``(B, L, d_x)`` and ``log_evidence``
        ``(B, L)``, and the final ``particles`` (detached, batch ``[B, N]``).

    >>> import torch
    >>> from oldpf_td.modules.known import random_walk_dynamics, identity_measurement
    >>> from oldpf_td.modules.priors import GaussianPrior
    >>> from oldpf_td.modules.filter import build_filter
    >>> pf = build_filter(dynamics=random_walk_dynamics(2), measurement=identity_measurement(2),
    ...                   prior=GaussianPrior(torch.zeros(2), torch.eye(2)), num_particles=10)
    >>> loss = OnlineELBOLoss(pf)
    >>> out = loss(TensorDict({"observation": torch.randn(3, 5, 2)}, [3, 5]))
    >>> out["loss_elbo"].shape, out["particles"].batch_size
    (torch.Size([]), torch.Size([3, 10]))
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable keys: ``observation`` (read from the window)."""

        observation: str = "observation"

    default_keys = _AcceptedKeys
    deterministic_sampling_mode = ExplorationType.RANDOM

    def __init__(self, particle_filter: ParticleFilter, ensemble_size: int | None = None) -> None:
        super().__init__()
        self.particle_filter = particle_filter
        self.ensemble_size = ensemble_size

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def forward(self, tensordict: TensorDictBase, particles: TensorDictBase | None = None) -> TensorDict:
        """Run the window and return the loss, diagnostics and the carried particles."""
        outputs, final = run_window(self.particle_filter, tensordict, self.tensor_keys.observation, particles)
        log_evidence = outputs.get("log_evidence")
        per_stream = log_evidence.sum(-1)
        members = self.ensemble_size or 1
        loss = -per_stream.sum() / (per_stream.shape[0] / members)
        return TensorDict(
            {
                "loss_elbo": loss,
                "elbo": per_stream.detach().mean(),
                **window_diagnostics(outputs),
                "estimate": outputs.get("estimate").detach(),
                "log_evidence": log_evidence.detach(),
                "particles": final.detach(),
            },
            batch_size=[],
        )
