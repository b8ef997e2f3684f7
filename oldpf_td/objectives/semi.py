"""Semi-supervised online learning: the ELBO plus the labels a stream carries now and then."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase

from oldpf_td.data.labels import labelled_rows
from oldpf_td.modules.filter import ParticleFilter
from oldpf_td.objectives.elbo import OnlineELBOLoss

__all__ = ["LABEL_SCORES", "SemiSupervisedLoss"]


def _gaussian_score(residual: torch.Tensor) -> torch.Tensor:
    return 0.5 * residual.square()


def _robust_score(residual: torch.Tensor) -> torch.Tensor:
    return torch.sqrt(1.0 + residual.square()) - 1.0


#: A label's score of each standardised residual coordinate ``r``, by name.
LABEL_SCORES = {"gaussian": _gaussian_score, "robust": _robust_score}


class SemiSupervisedLoss(OnlineELBOLoss):
    """Minus the window's ELBO, plus a Gaussian score of the labelled steps' estimates.

    ``loss_elbo`` is :class:`OnlineELBOLoss`'s. ``loss_labels`` scores each labelled step as
    an observation of the state with standard deviation ``label_scale / sqrt(weight)`` per
    coordinate: ``0.5 * weight * sum_k ((x_hat_k - x_k) / label_scale_k)^2``, summed over the
    window's labelled steps and averaged over the streams as the ELBO is (so both are nats a
    stream). ``label_scale`` carries the state's units, so ``weight`` does not depend on them:
    the experiments use the pre-training states' one-step increment scale, so that a label
    off by one typical step costs ``weight / 2`` nats a coordinate. A window without a label
    is a pure ELBO step (``loss_labels = 0``).

    ``score="robust"`` replaces the Gaussian score ``0.5 r^2`` of each standardised coordinate
    ``r = (x_hat_k - x_k) / label_scale_k`` by the pseudo-Huber ``sqrt(1 + r^2) - 1``: the same
    near ``r = 0``, linear far from it, so its gradient is at most ``weight / label_scale_k``
    a coordinate. A filter far from a label (hundreds of scales) then gets a bounded step
    rather than one that grows with its error (``docs/results/report.md``, the label curve).

    ``assimilate=True`` also conditions the filter on each label: after a labelled step the
    cloud is set to the label (an exact label's posterior), so the filter goes on from the
    true state, as a deployed filter would after a GPS fix
    (:class:`~oldpf_td.modules.filter.ParticleFilter`'s ``labels``). The step's own outputs
    (its estimate before the label) are kept, so its error is not zero by construction.

    Labels are read from ``label`` (the ``state`` of the stream by default): NaN rows are
    unlabelled steps; a partly NaN row is refused, naming it
    (:func:`~oldpf_td.data.labels.labelled_rows`).

    Args:
        particle_filter: the filter whose parameters are learned.
        label_scale: ``(d_x,)`` or a float, in the state's units.
        weight: the labels' weight (see above; positive).
        score: ``"gaussian"`` (default) or ``"robust"`` (see above).
        assimilate: condition the cloud on each label (see above; default ``False``).
        ensemble_size: as :class:`OnlineELBOLoss`.
        **elbo_options: as :class:`OnlineELBOLoss`.

    >>> from tensordict import TensorDict
    >>> from oldpf_td.modules.linear_gaussian import random_walk_dynamics, identity_measurement
    >>> from oldpf_td.modules.priors import GaussianPrior
    >>> from oldpf_td.modules.filter import build_filter
    >>> pf = build_filter(dynamics=random_walk_dynamics(2), measurement=identity_measurement(2),
    ...                   prior=GaussianPrior(torch.zeros(2), torch.eye(2)), num_particles=10)
    >>> state = torch.full((3, 5, 2), float("nan"))
    >>> state[:, 4] = 0.0                                   # one labelled step a stream
    >>> window = TensorDict({"observation": torch.randn(3, 5, 2), "state": state}, [3, 5])
    >>> out = SemiSupervisedLoss(pf, label_scale=1.0)(window)
    >>> bool(out["loss_labels"] > 0), out["labelled_steps"].item()
    (True, 3)
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable keys: ``observation``, the sparse labels ``label`` and the keyed
        ``particles`` state."""

        observation: str = "observation"
        label: str = "state"
        particles: str = "particles"

    default_keys = _AcceptedKeys

    def __init__(
        self,
        particle_filter: ParticleFilter,
        label_scale: float | torch.Tensor,
        weight: float = 1.0,
        ensemble_size: int | None = None,
        score: str = "gaussian",
        assimilate: bool = False,
        **elbo_options,
    ) -> None:
        super().__init__(particle_filter, ensemble_size=ensemble_size, **elbo_options)
        if isinstance(weight, bool) or not isinstance(weight, (int, float)) or not weight > 0:
            raise ValueError(f"weight: expected a positive number, got {weight!r}")
        if score not in LABEL_SCORES:
            raise ValueError(f"score: expected one of {list(LABEL_SCORES)}, got {score!r}")
        self.score = score
        scale = torch.as_tensor(label_scale, dtype=torch.get_default_dtype())
        if scale.dim() > 1 or not bool((scale > 0).all()) or not bool(torch.isfinite(scale).all()):
            raise ValueError(f"label_scale: expected a positive float or (d_x,) tensor, got {label_scale!r}")
        if scale.dim() == 1 and scale.numel() != particle_filter.state_dim:
            raise ValueError(
                f"label_scale: expected {particle_filter.state_dim} values (d_x), got {scale.numel()}"
            )
        if not isinstance(assimilate, bool):
            raise ValueError(f"assimilate: expected True or False, got {assimilate!r}")
        self.weight, self.assimilate = float(weight), assimilate
        self.register_buffer("label_scale", scale)

    def _conditioning_labels(self, tensordict: TensorDictBase) -> torch.Tensor | None:
        key = self.tensor_keys.label
        if not self.assimilate or key not in tensordict.keys():
            return None
        return tensordict.get(key)

    def _extra_losses(
        self, tensordict: TensorDictBase, outputs: TensorDictBase, members: int
    ) -> dict[str, torch.Tensor]:
        estimate = outputs.get("estimate")
        key = self.tensor_keys.label
        if key not in tensordict.keys():
            zero = estimate.new_zeros(())
            return {"loss_labels": zero, "labelled_steps": torch.zeros((), dtype=torch.long)}
        label = tensordict.get(key)
        if label.shape != estimate.shape:
            raise ValueError(f"{key!r}: expected shape {tuple(estimate.shape)}, got {tuple(label.shape)}")
        labelled = labelled_rows(label, key=key)
        residual = (estimate - torch.nan_to_num(label)) / self.label_scale.to(estimate)
        per_step = LABEL_SCORES[self.score](residual).sum(-1)
        scored = torch.where(labelled, per_step, torch.zeros_like(per_step))
        loss = self.weight * scored.sum() / (estimate.shape[0] / members)
        return {"loss_labels": loss, "labelled_steps": labelled.sum()}
