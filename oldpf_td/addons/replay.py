"""Replay of the labelled pre-training trajectories during online learning.

The online ELBO sees only observations, so it cannot tell the true state coordinates from
any re-mapping of them that explains the observations as well (``docs/results/README.md``,
"Without the shift"). The pre-training set has labels: a supervised loss on a few of its
trajectories, added to each online step, ties the state's meaning to them while the ELBO
fits the online stream (rehearsal, as in continual learning). :class:`PretrainReplay`
draws those trajectories; :class:`SupervisedReplay`, a plug-in of
:class:`~oldpf_td.online.OnlineLearner` (``plugins=``), adds the loss to each online step.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import torch
from tensordict import TensorDictBase

from oldpf_td.checks import check_integer
from oldpf_td.objectives import SupervisedLoss
from oldpf_td.optim import guard_finite

if TYPE_CHECKING:
    from oldpf_td.online import OnlineLearner

__all__ = ["PretrainReplay", "SupervisedReplay", "member_orders"]


def member_orders(members: int, per_member: int, generator: torch.Generator) -> torch.Tensor:
    """Each member's own rows in a fresh random order, as row indices of the stacked set.

    Member ``k`` owns rows ``k * per_member .. (k + 1) * per_member - 1``; the result has
    shape ``(members, per_member)`` and one ``randperm`` per member, in member order.

    >>> member_orders(2, 3, torch.Generator().manual_seed(0)).sort(1).values.tolist()
    [[0, 1, 2], [3, 4, 5]]
    """
    orders = torch.stack([torch.randperm(per_member, generator=generator) for _ in range(members)])
    return orders + (torch.arange(members) * per_member).unsqueeze(1)


class PretrainReplay:
    """Draw mini-batches of labelled pre-training trajectories, each member from its own.

    Args:
        trajectories: batch ``[E * M, T0]`` with ``observation`` and ``state``: ``E``
            member-contiguous blocks of ``M`` trajectories, as pre-training takes them.
        weight: the factor on the replayed supervised loss in each online step (positive).
        ensemble_size: ``E`` (``None``: one filter).
        batch_size: trajectories drawn per member per online step.
        length: steps of each drawn slice (``None``: the whole trajectory, as in
            pre-training); a shorter slice starts at a uniform time, from fresh prior
            particles as every pre-training trajectory does.
        generator: the random draws' generator (default: seeded with 0).

    Raises:
        KeyError: if ``observation`` or ``state`` is missing.
        ValueError: for a bad weight, size or length.

    >>> from tensordict import TensorDict
    >>> rows = torch.arange(6.0).reshape(6, 1, 1).expand(6, 8, 2)  # each trajectory's state: its row
    >>> data = TensorDict({"observation": torch.randn(6, 8, 2), "state": rows}, [6, 8])
    >>> replay = PretrainReplay(data, weight=1.0, ensemble_size=2, batch_size=2, length=5)
    >>> batch = replay.sample()
    >>> batch.batch_size
    torch.Size([4, 5])
    >>> batch["state"][:2].max().item() < 3 <= batch["state"][2:].min().item()  # member 0: rows 0-2
    True
    """

    def __init__(
        self,
        trajectories: TensorDictBase,
        weight: float,
        ensemble_size: int | None = None,
        batch_size: int = 1,
        length: int | None = None,
        generator: torch.Generator | None = None,
    ) -> None:
        for key in ("observation", "state"):
            if key not in trajectories.keys():
                raise KeyError(f"replayed trajectories need the key {key!r}")
        if trajectories.batch_dims != 2:
            raise ValueError(
                f"trajectories: expected batch size [E * M, T0], got {list(trajectories.batch_size)}"
            )
        if not weight > 0:
            raise ValueError(f"replay weight (replay.weight) must be positive, got {weight!r}")
        self.members = ensemble_size or 1
        total, steps = trajectories.batch_size
        if total % self.members:
            raise ValueError(f"{total} trajectories cannot be split among {self.members} ensemble members")
        self.per_member = total // self.members
        check_integer("batch_size", batch_size, 1)
        if batch_size > self.per_member:
            raise ValueError(f"replay batch_size must be at most {self.per_member} (trajectories per member)")
        self.length = steps if length is None else length
        check_integer("length", self.length, 1)
        if self.length > steps:
            raise ValueError(f"replay length must be at most the trajectories' {steps} steps, got {length}")
        self.trajectories = trajectories
        self.weight = float(weight)
        self.batch_size = batch_size
        self.generator = generator or torch.Generator().manual_seed(0)

    def sample(self) -> TensorDictBase:
        """``batch_size`` slices per member, member by member: batch ``[E * batch_size, length]``.

        The rows are drawn without replacement within each member; all slices of one
        draw start at the same time step.
        """
        rows = member_orders(self.members, self.per_member, self.generator)[:, : self.batch_size].reshape(-1)
        latest_start = self.trajectories.batch_size[1] - self.length
        start = int(torch.randint(latest_start + 1, (), generator=self.generator))
        return self.trajectories[rows.to(self.trajectories.device), start : start + self.length]

    def state_dict(self) -> dict[str, torch.Tensor]:
        """The generator's state, for checkpoints."""
        return {"generator": self.generator.get_state()}

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        """Restore :meth:`state_dict`."""
        self.generator.set_state(state["generator"])


class SupervisedReplay:
    """A learner plug-in: each optimiser step adds ``draws.weight`` times the supervised loss
    (summed over the members) of a fresh draw of labelled pre-training trajectories.

    With the ``replay`` method, which does not learn from the window, that loss is the whole
    step's. The window's metrics get ``replay_loss`` (the first step's unweighted loss); the
    checkpoint set-up gets ``replay`` (weight, batch size and length), and the checkpoints the
    draws' generator.

    Args:
        draws: the trajectories and how they are drawn.

    >>> from tensordict import TensorDict
    >>> from oldpf_td import GaussianPrior, OnlineLearner, make_optimizer, nf_dpf
    >>> pf = nf_dpf(2, 2, GaussianPrior(torch.zeros(2), torch.eye(2)), num_particles=8, hidden=(4,))
    >>> labelled = TensorDict({"observation": torch.randn(4, 8, 2), "state": torch.randn(4, 8, 2)}, [4, 8])
    >>> replay = SupervisedReplay(PretrainReplay(labelled, weight=0.5, batch_size=2))
    >>> learner = OnlineLearner(pf, "replay", make_optimizer(pf.parameters()), plugins=[replay])
    >>> stream = TensorDict({"observation": torch.randn(2, 20, 2)}, [2, 20])
    >>> [m["replay_loss"] > 0 for m in learner.run(stream).metrics]
    [True, True]
    >>> learner.setup(stream)["replay"]
    {'weight': 0.5, 'batch_size': 2, 'length': 8}
    """

    def __init__(self, draws: PretrainReplay) -> None:
        self.draws = draws
        self.loss: SupervisedLoss | None = None
        self._first: float | None = None  # the window's first replayed loss

    def attach(self, learner: OnlineLearner) -> None:
        """Build the supervised loss on the learner's filter and ensemble."""
        self.loss = SupervisedLoss(learner.particle_filter, ensemble_size=learner.ensemble_size)

    def extra_loss(self, learner: OnlineLearner, where: str) -> torch.Tensor:
        """``weight`` times the supervised loss of a fresh draw.

        Raises:
            oldpf_td.optim.NonFiniteError: the replayed loss is not finite (``where`` names
                the window).
        """
        assert self.loss is not None, "attach the plug-in to a learner first"
        loss = self.loss(self.draws.sample())["loss_supervised"]
        guard_finite(loss.detach(), "replayed loss", where)
        if self._first is None:
            self._first = loss.item()
        return self.draws.weight * loss

    def metrics(self, learner: OnlineLearner, window_index: int) -> dict[str, float]:
        """``replay_loss``: the window's first replayed loss (unweighted; ``NaN`` if none)."""
        first, self._first = self._first, None
        return {"replay_loss": math.nan if first is None else first}

    def setup(self) -> dict[str, Any]:
        """``replay``: a resume must draw the same way."""
        draws = self.draws
        return {"replay": {"weight": draws.weight, "batch_size": draws.batch_size, "length": draws.length}}

    def state_dict(self) -> dict[str, torch.Tensor]:
        """The draws' generator state, for checkpoints."""
        return self.draws.state_dict()

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        """Restore :meth:`state_dict`."""
        self.draws.load_state_dict(state)
