"""The supervised loss for pre-training and the oracle baseline."""

from __future__ import annotations

from dataclasses import dataclass

from tensordict import TensorDict, TensorDictBase
from torchrl.envs.utils import ExplorationType
from torchrl.objectives import LossModule

from oldpf_td.modules.filter import ParticleFilter
from oldpf_td.objectives.common import carried_particles, run_window, window_diagnostics

__all__ = ["SupervisedLoss"]


class SupervisedLoss(LossModule):
    """Error of the weighted-mean estimate against the true state.

    ``"mse"`` (the published code's loss): the mean over streams and steps of
    the squared Euclidean error ``||x_hat_t - x_t||^2``; ``"rmse"``: its square
    root. The estimate is the weighted mean of the proposed particles, before
    resampling.

    Args:
        particle_filter: the filter whose parameters are learned.
        error: ``"mse"`` or ``"rmse"``.
        ensemble_size: number of independent members ``E`` (``None``: one); the
            members' losses are summed into ``loss_supervised``, and each member's
            share is returned, detached, as ``loss_per_member`` (shape ``(E,)``).

    >>> import torch
    >>> from oldpf_td.modules.linear_gaussian import random_walk_dynamics, identity_measurement
    >>> from oldpf_td.modules.priors import GaussianPrior
    >>> from oldpf_td.modules.filter import build_filter
    >>> pf = build_filter(dynamics=random_walk_dynamics(2), measurement=identity_measurement(2),
    ...                   prior=GaussianPrior(torch.zeros(2), torch.eye(2)), num_particles=10)
    >>> window = TensorDict({"observation": torch.randn(3, 5, 2), "state": torch.randn(3, 5, 2)}, [3, 5])
    >>> SupervisedLoss(pf)(window)["loss_supervised"].shape
    torch.Size([])
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable keys: ``observation``, the ground-truth ``state`` and the keyed
        ``particles`` state (read at the window's first step where it has one)."""

        observation: str = "observation"
        state: str = "state"
        particles: str = "particles"

    default_keys = _AcceptedKeys
    deterministic_sampling_mode = ExplorationType.RANDOM

    def __init__(
        self, particle_filter: ParticleFilter, error: str = "mse", ensemble_size: int | None = None
    ) -> None:
        super().__init__()
        if error not in ("mse", "rmse"):
            raise ValueError(f"error must be 'mse' or 'rmse', got {error!r}")
        self.particle_filter = particle_filter
        self.error = error
        self.ensemble_size = ensemble_size

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def forward(self, tensordict: TensorDictBase, particles: TensorDictBase | None = None) -> TensorDict:
        """Run the window and return ``loss_supervised``, diagnostics and the carried particles."""
        state_key = self.tensor_keys.state
        if state_key not in tensordict.keys(include_nested=True):
            raise KeyError(
                f"SupervisedLoss needs the ground-truth key {state_key!r} in the window "
                "(pre-training and the oracle only)"
            )
        particles = carried_particles(tensordict, particles, self.tensor_keys.particles)
        outputs, final = run_window(self.particle_filter, tensordict, self.tensor_keys.observation, particles)
        estimate = outputs.get("estimate")
        state = tensordict.get(state_key)
        if state.shape != estimate.shape:
            raise ValueError(
                f"{state_key!r}: expected shape {tuple(estimate.shape)}, got {tuple(state.shape)}"
            )
        squared = (estimate - state).square().sum(-1)
        members = self.ensemble_size or 1
        per_member = squared.reshape(members, -1).mean(-1)
        if self.error == "rmse":
            per_member = per_member.sqrt()
        return TensorDict(
            {
                "loss_supervised": per_member.sum(),
                "loss_per_member": per_member.detach(),
                **window_diagnostics(outputs),
                "estimate": estimate.detach(),
                "log_evidence": outputs.get("log_evidence").detach(),
                "particles": final.detach(),
            },
            batch_size=[],
        )
