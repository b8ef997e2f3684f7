"""Supervised pre-training of a filter's components (the offline stage before online learning).

:func:`pretrain` fits a filter on labelled trajectories, by its filtering error (the paper's
objective) or by each component's likelihood (``objective="likelihood"``, the converged profile
of :mod:`oldpf_td.offline_profile`). Online learning is in :mod:`oldpf_td.online`, the optimiser
helpers in :mod:`oldpf_td.optim`.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable

import torch
from tensordict import TensorDictBase
from torch import nn

from oldpf_td.addons.best_members import BestMembers
from oldpf_td.addons.replay import member_orders
from oldpf_td.modules.filter import ParticleFilter
from oldpf_td.modules.fused_step import recompile_limit
from oldpf_td.objectives import ComponentLikelihoodLoss, SupervisedLoss
from oldpf_td.offline_profile import (
    AdaptiveClip,
    ConvergedOptions,
    LossNoise,
    MemberStepScale,
    PretrainReport,
    cosine_factor,
)
from oldpf_td.optim import (
    check_grad_clip,
    clip_gradients,
    guard_finite,
    member_norms,
    total_norm,
)

__all__ = [
    "PRETRAIN_OBJECTIVES",
    "pretrain",
]

#: Pre-training objectives: the filtering error (the paper's) or each component's likelihood.
PRETRAIN_OBJECTIVES = ("filter", "likelihood")


def _member_batches(
    num_members: int, per_member: int, batch_size: int, generator: torch.Generator
) -> list[torch.Tensor]:
    """One epoch of shuffled mini-batches, each member drawing from its own trajectories."""
    orders = member_orders(num_members, per_member, generator)
    steps = per_member // batch_size
    return [orders[:, s * batch_size : (s + 1) * batch_size].reshape(-1) for s in range(steps)]


def pretrain(
    particle_filter: ParticleFilter,
    trajectories: TensorDictBase,
    optimizer: torch.optim.Optimizer,
    *,
    epochs: int = 1,
    batch_size: int = 10,
    error: str = "mse",
    ensemble_size: int | None = None,
    grad_clip: float | None = None,
    generator: torch.Generator | None = None,
    callback: Callable[[int, float], None] | None = None,
    chunk_size: int | None = None,
    member_losses: list[list[float]] | None = None,
    keep_best: bool = False,
    converged: ConvergedOptions | None = None,
    validation: TensorDictBase | None = None,
    report: PretrainReport | None = None,
    objective: str = "filter",
) -> list[float]:
    """Supervised pre-training on offline trajectories with ground truth.

    Each step filters a mini-batch of trajectories from fresh prior particles
    and minimises :class:`SupervisedLoss`. With an ensemble, ``trajectories``
    holds ``E`` member-contiguous blocks of ``M`` trajectories (batch ``[E*M, T]``)
    and each member trains on its own block.

    ``chunk_size`` (trajectories per member per backward pass, dividing
    ``batch_size``) accumulates the gradient of a mini-batch over several
    smaller passes: the same MSE gradient, with the memory of the unrolled graph
    divided by ``batch_size / chunk_size`` (many seeds at once need it).

    ``grad_clip`` bounds the gradient norm, each member's by itself in an ensemble.

    ``member_losses``, when given, receives each step's loss per member (a list
    of ``E`` floats, summing to the step's loss): the sum hides a member whose
    pre-training diverges among ones that do not.

    ``keep_best`` ends each member with the parameters (and optimiser moments) it
    had at its lowest loss (:class:`~oldpf_td.addons.best_members.BestMembers`), instead
    of those after the last step, for a pre-training that diverges. Off by default:
    the published protocol keeps the last, and on the tracking task keeping the best
    did not lower the lost seeds (``docs/results/README.md``).

    ``converged`` (with ``validation``, held-out trajectories laid out like
    ``trajectories``) adds the converged profile of :mod:`oldpf_td.offline_profile`: a cosine
    schedule, adaptive gradient clipping, the blow-up guard and the choice of each member's
    parameters by validation loss; ``report`` receives what happened
    (:class:`~oldpf_td.offline_profile.PretrainReport`). The learning rate is put back to its
    starting value at the end, for the online stage.

    ``objective="likelihood"`` minimises
    :class:`~oldpf_td.objectives.ComponentLikelihoodLoss` instead of the filtering error
    (``"filter"``, the paper's): each component fitted by teacher-forced maximum likelihood.

    A filter with ``compile_step=True`` pre-trains compiled: the filtering objective runs its
    compiled step, the likelihood objective its densities through ``torch.compile``
    (:class:`~oldpf_td.objectives.ComponentLikelihoodLoss`'s ``compiled``); the numbers equal
    the eager ones to float tolerance.

    Args:
        particle_filter: the filter whose parameters are fitted.
        trajectories: TensorDict of batch ``[B, T]`` with ``observation`` and ``state``.
        optimizer: the optimiser of the filter's parameters.
        epochs: passes over the trajectories.
        batch_size: trajectories per member in a mini-batch.
        error: :class:`SupervisedLoss`'s error (``mse`` for chunked passes).
        ensemble_size: independent members ``E`` (``None``: one).
        grad_clip: the gradient-norm bound (see above; ``None``: none).
        generator: where the mini-batches' order comes from (``None``: seeded with 0); the
            filter draws from torch's default generator.
        callback: called as ``callback(step, loss)`` after each optimiser step.
        chunk_size: trajectories per member in a backward pass (see above).
        member_losses: receives each step's loss per member (see above).
        keep_best: end each member at its lowest loss (see above).
        converged: the converged profile's options (see above; ``None``: off).
        validation: held-out trajectories for ``converged``.
        report: receives what the converged profile did.
        objective: ``filter`` (the paper's) or ``likelihood`` (see above).

    Returns:
        the loss of every step (summed over the members).
    """
    members = ensemble_size or 1
    total = trajectories.batch_size[0]
    if total % members:
        raise ValueError(f"{total} trajectories cannot be split among {members} ensemble members")
    per_member = total // members
    if not 1 <= batch_size <= per_member:
        raise ValueError(f"batch_size must lie in [1, {per_member}], got {batch_size}")
    check_grad_clip(grad_clip)
    chunk_size = batch_size if chunk_size is None else chunk_size
    if chunk_size < 1 or batch_size % chunk_size:
        raise ValueError(f"chunk_size must divide batch_size {batch_size}, got {chunk_size}")
    if chunk_size != batch_size and error != "mse":
        raise ValueError("chunked pre-training needs error='mse' (a mean of chunk means)")
    chunks = batch_size // chunk_size
    generator = generator or torch.Generator().manual_seed(0)
    if objective not in PRETRAIN_OBJECTIVES:
        raise ValueError(f"objective must be one of {list(PRETRAIN_OBJECTIVES)}, got {objective!r}")
    if objective == "likelihood":
        compiled = particle_filter.compile_step
        loss_module = ComponentLikelihoodLoss(particle_filter, ensemble_size, compiled=compiled)
        loss_key = "loss_likelihood"
    else:
        loss_module = SupervisedLoss(particle_filter, error=error, ensemble_size=ensemble_size)
        loss_key = "loss_supervised"
    parameters = [p for group in optimizer.param_groups for p in group["params"]]
    best = BestMembers(parameters, optimizer, ensemble_size) if keep_best else None
    profile = _Profile(converged, validation, loss_module, parameters, optimizer, ensemble_size, report)
    total_steps = epochs * (per_member // batch_size)
    losses: list[float] = []
    # One raised recompile limit for the whole run, not a config patch a compiled call.
    with recompile_limit() if particle_filter.compile_step else contextlib.nullcontext():
        for _ in range(epochs):
            for index in _member_batches(members, per_member, batch_size, generator):
                profile.schedule(len(losses), total_steps)
                optimizer.zero_grad(set_to_none=True)
                where = f"pre-training step {len(losses)}"
                step_losses = torch.zeros(())  # becomes (E,) on the loss's device
                for part in index.reshape(members, chunks, chunk_size).unbind(1):
                    out = loss_module(trajectories[part.reshape(-1)])
                    chunk_loss = out[loss_key] / chunks
                    guard_finite(chunk_loss.detach(), "loss", where)
                    chunk_loss.backward()
                    step_losses = step_losses + out["loss_per_member"] / chunks
                step_losses = step_losses.cpu()  # one transfer per step, not per chunk
                grad_norm = clip_gradients(parameters, grad_clip, ensemble_size)
                guard_finite(grad_norm, "gradient norm", where)
                if best is not None:
                    best.record(step_losses)
                # One filter's norm before clipping is the adaptive clip's (the same call's value).
                unclipped = grad_norm.reshape(1).cpu() if grad_clip is None and members == 1 else None
                profile.step(len(losses), step_losses, unclipped)
                losses.append(step_losses.sum().item())
                if member_losses is not None:
                    member_losses.append(step_losses.tolist())
                if callback is not None:
                    callback(len(losses), losses[-1])
    if best is not None:
        best.restore()
    profile.finish(len(losses))
    return losses


class _Profile:
    """The converged profile's hooks in :func:`pretrain` (a plain optimiser step when off)."""

    def __init__(
        self,
        options: ConvergedOptions | None,
        validation: TensorDictBase | None,
        loss_module: SupervisedLoss,
        parameters: list[nn.Parameter],
        optimizer: torch.optim.Optimizer,
        ensemble_size: int | None,
        report: PretrainReport | None,
    ) -> None:
        if options is not None and validation is None:
            raise ValueError("the converged pre-training profile needs validation trajectories")
        self.options, self.validation, self.loss_module = options, validation, loss_module
        self.parameters, self.optimizer, self.ensemble_size = parameters, optimizer, ensemble_size
        self.report = report if report is not None else PretrainReport()
        self.members = ensemble_size or 1
        self.first: torch.Tensor | None = None
        self.base_lrs = [group["lr"] for group in optimizer.param_groups]
        if options is None:
            return
        self.scale = MemberStepScale(parameters, self.members)
        self.clip = None
        if options.clip_factor is not None:
            self.clip = AdaptiveClip(options.clip_factor, options.clip_window, self.members)
        self.train_best = BestMembers(parameters, optimizer, ensemble_size)
        self.noise = LossNoise(options.clip_window, self.members)
        self.validation_best = BestMembers(parameters, optimizer, ensemble_size)

    def schedule(self, step: int, total: int) -> None:
        if self.options is None:
            return
        factor = cosine_factor(step, total, self.options.min_lr_ratio)
        for group, base in zip(self.optimizer.param_groups, self.base_lrs, strict=True):
            group["lr"] = base * factor

    def step(self, step: int, step_losses: torch.Tensor, grad_norm: torch.Tensor | None = None) -> None:
        """Validate, guard, clip, then take the (per-member scaled) optimiser step; ``grad_norm``
        (one filter's gradient norm, when already computed) saves computing it again."""
        self.report.train.append(step_losses.tolist())
        options = self.options
        if options is None:
            self.optimizer.step()
            return
        if step % options.validate_every == 0:
            self._validate(step)
        blown = torch.zeros(self.members, dtype=torch.bool)
        losses = step_losses.double()
        if self.first is None:
            self.first = losses
        if options.guard_factor is not None:
            lowest = self.train_best.lowest
            tolerance = torch.maximum((self.first - lowest).clamp_min(0.0), self.noise.floor())
            blown = losses - lowest > (options.guard_factor - 1.0) * tolerance
            blown &= torch.isfinite(lowest)
        self.noise.record(losses)
        self.train_best.record(torch.where(blown, torch.inf, losses))
        if bool(blown.any()):
            self.train_best.restore(blown)
            self.scale.factors = torch.where(blown, self.scale.factors / 2, self.scale.factors)
            self.report.restores += [(step, int(m)) for m in blown.nonzero().flatten()]
        if self.clip is not None:
            norms = _member_grad_norms(self.parameters, self.members) if grad_norm is None else grad_norm
            limits = self.clip.limits(norms)
            clip_scale = (limits / (norms + 1e-12)).clamp(max=1.0)
            if not bool((clip_scale == 1.0).all()):  # a scale of 1 leaves every gradient as it is
                _scale_member_grads(self.parameters, clip_scale, self.members)
        factors = self.scale.factors
        self.scale.factors = torch.where(blown, 0.0, factors)  # a restored member skips this step
        self.scale.step(self.optimizer)
        self.scale.factors = factors

    def _validate(self, step: int) -> None:
        with torch.no_grad():
            out = self.loss_module(self.validation)
        losses = out["loss_per_member"].cpu().double()
        self.report.validation.append((step, losses.tolist()))
        self.validation_best.record(losses)

    def finish(self, steps: int) -> None:
        for group, base in zip(self.optimizer.param_groups, self.base_lrs, strict=True):
            group["lr"] = base
        if self.options is None:
            return
        self._validate(steps)
        self.validation_best.restore()
        passes = [s for s, _ in self.report.validation]
        self.report.chosen_steps = [passes[i] for i in self.validation_best.best_steps.tolist()]
        self.report.check_progress()


def _member_grad_norms(parameters: list[nn.Parameter], members: int) -> torch.Tensor:
    """Each member's gradient norm ``(E,)`` (float64); the member axis first when ``E > 1``."""
    grads = [p.grad for p in parameters if p.grad is not None]
    if not grads:
        return torch.zeros(members, dtype=torch.float64)
    if members == 1:
        return total_norm(grads).reshape(1).cpu()
    return torch.linalg.vector_norm(torch.stack(member_norms(grads, members)), dim=0).cpu()


def _scale_member_grads(parameters: list[nn.Parameter], factors: torch.Tensor, members: int) -> None:
    grads = [p.grad for p in parameters if p.grad is not None]
    if members == 1 and grads and len({(g.dtype, g.device) for g in grads}) == 1:
        torch._foreach_mul_(grads, factors.to(grads[0].dtype).to(grads[0].device).reshape(()))
        return
    for p in parameters:
        if p.grad is None:
            continue
        shape = (-1, *([1] * (p.grad.dim() - 1))) if members > 1 else ()
        p.grad.mul_(factors.to(p.grad.dtype).to(p.grad.device).reshape(shape))
