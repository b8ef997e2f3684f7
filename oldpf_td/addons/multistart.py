"""OL-DPF from several starts of one physical constant, followed by its evidence.

The ELBO of the tracking filter with the known kinematic form is bimodal in the turn
constant ``a`` (``docs/results/tracking-diagnosis.md``): gradient steps from the
pre-trained value stay in its basin. :func:`widen_to_starts` turns a pre-trained filter of
``E`` members into one of ``E * C`` members, where member ``e * C + c`` is a copy of member
``e`` with its turn constant set to candidate ``c`` (candidate 0 keeps the pre-trained
value). Each candidate then learns online by the ELBO on its own copy of the stream, and
:func:`~oldpf_td.addons.selection.select_by_evidence` follows, window by window, the candidate
whose discounted ELBO has been best so far: still no ground truth, and causal.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from torch import nn

from oldpf_td.modules.filter import ParticleFilter

__all__ = ["replicate_streams", "widen_to_starts"]


def _turn_dynamics(particle_filter: ParticleFilter) -> nn.Module:
    dynamics = particle_filter.step.module["propose"].dynamics
    if not getattr(dynamics, "learn_turn", False):
        raise ValueError(
            "starts need dynamics with a learned turn constant (TrackingDynamics(learn_turn=True); "
            f"config: filter.dynamics=known on tracking), got {type(dynamics).__name__}"
        )
    return dynamics


def widen_to_starts(
    pretrained: ParticleFilter, wide: ParticleFilter, members: int, starts: Sequence[float]
) -> None:
    """Load ``pretrained`` (``members`` members) into ``wide`` (``members * C`` members), in place.

    ``wide`` must be built like ``pretrained`` with ensemble size ``members * C``,
    ``C = 1 + len(starts)``. Every parameter of member ``e`` is copied to members
    ``e * C .. e * C + C - 1``; then the turn constant of member ``e * C + c`` is set to
    ``starts[c - 1]`` for ``c >= 1`` (``c = 0`` keeps the pre-trained value). Buffers
    (shared by all members) are copied as they are.

    >>> from oldpf_td.experiments.tasks.tracking.simulator import tracking_params
    >>> from oldpf_td.modules.filter import build_filter
    >>> from oldpf_td.modules.priors import GaussianPrior
    >>> from oldpf_td.experiments.tasks.tracking.models import TrackingDynamics, TrackingMeasurement
    >>> def known(e):
    ...     return build_filter(dynamics=TrackingDynamics(tracking_params("pretrain"), 100.0, True, e),
    ...                         measurement=TrackingMeasurement(tracking_params("pretrain")),
    ...                         prior=GaussianPrior(torch.zeros(5), torch.eye(5)), num_particles=8)
    >>> wide = known(6)
    >>> widen_to_starts(known(2), wide, members=2, starts=[-5.0, 0.0])
    >>> wide.step.module["propose"].dynamics.a.tolist()
    [5.0, -5.0, 0.0, 5.0, -5.0, 0.0]
    """
    candidates = 1 + len(starts)
    _turn_dynamics(pretrained)  # both filters must have the learned turn
    turn = _turn_dynamics(wide).a
    source = dict(pretrained.named_parameters())
    with torch.no_grad():
        for name, target in wide.named_parameters():
            if name not in source:
                raise ValueError(f"the wide filter has a parameter {name!r} the pre-trained one lacks")
            value = source[name]
            if members == 1 and target.shape == (candidates, *value.shape):
                target.copy_(value.unsqueeze(0).expand_as(target))
            elif target.shape == (members * candidates, *value.shape[1:]) and value.shape[0] == members:
                target.copy_(value.repeat_interleave(candidates, dim=0))
            else:
                raise ValueError(
                    f"parameter {name!r}: expected {members} x {candidates} members, got shapes "
                    f"{tuple(value.shape)} (pre-trained) and {tuple(target.shape)} (wide)"
                )
        buffers = dict(pretrained.named_buffers())
        for name, target in wide.named_buffers():
            target.copy_(buffers[name])
        turn.view(members, candidates)[:, 1:] = torch.tensor(list(starts), dtype=turn.dtype)


def replicate_streams(stream: TensorDictBase, candidates: int) -> TensorDictBase:
    """Each stream's row repeated ``candidates`` times, consecutively: batch ``[B * C, T]``.

    >>> from tensordict import TensorDict
    >>> s = TensorDict({"observation": torch.arange(4.0).reshape(2, 2, 1)}, [2, 2])
    >>> replicate_streams(s, 3)["observation"][:, 0, 0].tolist()
    [0.0, 0.0, 0.0, 2.0, 2.0, 2.0]
    """
    index = torch.arange(stream.batch_size[0], device=stream.device).repeat_interleave(candidates)
    return stream[index]
