"""An evidence gate between the filter in use and the one that learns, as a learner plug-in.

Online learning here keeps two sets of parameters per ensemble member: the *incumbent*, which
filters the stream (its estimates are recorded and its particles carried), and the
*challenger*, which takes the optimiser's steps. On every window, before the step, the window
is filtered by both from the same carried particles with the same random draws (common random
numbers), and the challenger's gain in log-evidence over the incumbent is one more sample of a
sequential test. The challenger has not seen the window: its gain is a held-out (prequential)
score. The test's statistic is the discounted mean gain over its standard error (a ``t``
statistic with the windows weighted ``discount ** age``, so the effective number of windows
is ``(sum w)^2 / sum w^2``). Once that number reaches ``min_windows``, a statistic above
``threshold`` promotes the challenger (the incumbent takes its parameters), one below
``-threshold`` resets it to the incumbent (parameters and optimiser moments), and the test
starts again. A challenger whose evidence is not finite is reset at once. A member's step scale
(every optimiser step is multiplied by it, at most 1) is multiplied by ``grow`` at a promotion
and by ``shrink`` at a reset, so a member whose steps are too long learns with shorter ones.

So the filter in use changes only when a change has earned its place on data it was not
learned from, and online learning that cannot improve the held-out evidence does no harm. The
recorded estimates of a window are the incumbent's from before the window's decision: causal.
``threshold=0``, ``discount=0`` and ``min_windows=1`` judge each step alone on the next
window by the sign of its gain.

The score is the window's log-evidence (``log_evidence``, every library loss's output),
whatever the method minimises: a supervised method is judged by the evidence too.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import torch
from tensordict import TensorDictBase

from oldpf_td.addons.best_members import BestMembers, member_rows
from oldpf_td.modules.particle_state import carrying

if TYPE_CHECKING:
    from oldpf_td.online import OnlineLearner

__all__ = ["EvidenceGate", "member_evidence"]


def member_evidence(out: TensorDictBase, members: int) -> torch.Tensor:
    """Each ensemble member's window log-evidence ``(E,)``: the mean over its streams of the
    window's summed ``log_evidence`` (member ``k`` owns rows ``[k B/E, (k+1) B/E)``).

    Args:
        out: a loss module's output with the window's ``log_evidence`` ``(B, L)``.
        members: the ensemble members ``E`` (dividing ``B``).

    >>> from tensordict import TensorDict
    >>> out = TensorDict({"log_evidence": torch.tensor([[1.0, 2.0], [3.0, 4.0], [0.0, 0.0]])}, [])
    >>> member_evidence(out, 1).tolist(), member_evidence(out, 3).tolist()
    ([3.3333332538604736], [3.0, 7.0, 0.0])
    """
    if "log_evidence" not in out.keys():
        keys = sorted(out.keys())
        raise KeyError(f"the evidence gate needs the loss output's 'log_evidence'; keys: {keys}")
    per_stream = out.get("log_evidence").sum(-1)
    if per_stream.shape[0] % members:
        raise ValueError(f"'log_evidence': {per_stream.shape[0]} streams do not split into {members} members")
    return per_stream.reshape(members, -1).mean(-1)


class EvidenceGate:
    """Filter with an incumbent; promote the learning challenger only on held-out evidence.

    Args:
        threshold: the ``t`` statistic of the held-out gains that promotes the challenger, and
            minus which resets it; ``>= 0`` (3: a one-sided 0.1% level for one look).
        discount: the weight of the earlier windows' gains in ``[0, 1)`` (0: the last window's alone).
        min_windows: the effective number of windows the test needs before it decides, ``>= 1``.
        shrink: factor of a member's step scale at a reset, in ``(0, 1)``.
        grow: factor of its step scale at a promotion (the scale is at most 1), ``>= 1``.

    >>> from tensordict import TensorDict
    >>> from oldpf_td import GaussianPrior, OnlineLearner, make_optimizer, nf_dpf
    >>> pf = nf_dpf(2, 2, GaussianPrior(torch.zeros(2), torch.eye(2)), num_particles=8, hidden=(4,))
    >>> learner = OnlineLearner(pf, "ol_dpf", make_optimizer(pf.parameters()), plugins=[EvidenceGate()])
    >>> run = learner.run(TensorDict({"observation": torch.randn(2, 40, 2)}, [2, 40]))
    >>> sorted(k for k in run.metrics[0] if k.startswith("gate"))
    ['gate_gain', 'gate_promoted', 'gate_reset', 'gate_statistic', 'gate_step_scale']
    """

    def __init__(
        self,
        threshold: float = 3.0,
        discount: float = 0.95,
        min_windows: float = 5.0,
        shrink: float = 0.5,
        grow: float = 2.0,
    ) -> None:
        for name, value, ok in (
            ("threshold", threshold, threshold >= 0.0),
            ("discount", discount, 0.0 <= discount < 1.0),
            ("min_windows", min_windows, min_windows >= 1.0),
            ("shrink", shrink, 0.0 < shrink < 1.0),
            ("grow", grow, grow >= 1.0),
        ):
            if not ok:
                raise ValueError(f"gate.{name}: got {value!r}; expected {_RANGES[name]}")
        self.threshold, self.discount, self.min_windows = (
            float(threshold),
            float(discount),
            float(min_windows),
        )
        self.shrink, self.grow = float(shrink), float(grow)
        self.ensemble, self.members = False, 1
        self.parameters: list[torch.nn.Parameter] = []
        self.kept: BestMembers | None = None  # the incumbent's parameters and optimiser moments
        self.sums = torch.zeros(4, 1)  # per member: sum w, sum w g, sum w g^2, sum w^2
        self.statistic = torch.zeros(1)
        self.scale = torch.ones(1)
        self.last: list[torch.Tensor] = []
        self._recorded: TensorDictBase | None = None
        self._reset = torch.zeros(1, dtype=torch.bool)
        self._promoted = torch.zeros(1, dtype=torch.bool)

    def attach(self, learner: OnlineLearner) -> None:
        """The incumbent and the challenger start as the learner's parameters."""
        if learner.optimizer is None:
            raise ValueError("EvidenceGate gates optimiser steps: the learner has no optimizer")
        self.ensemble, self.members = learner.ensemble_size is not None, learner.ensemble_size or 1
        self.parameters = list(learner.parameters)
        self.kept = BestMembers(self.parameters, learner.optimizer, learner.ensemble_size)
        self.sums, self.scale = torch.zeros(4, self.members), torch.ones(self.members)
        self.statistic = torch.zeros(self.members)

    @torch.no_grad()
    def before_window(
        self,
        learner: OnlineLearner,
        window: TensorDictBase,
        particles: TensorDictBase | None,
        window_index: int,
    ) -> None:
        """Filter ``window`` with the incumbent, with the draws the learning pass will make."""
        self.last = [p.detach().clone() for p in self.parameters]
        self._reset = torch.zeros(self.members, dtype=torch.bool)
        self._promoted = torch.zeros(self.members, dtype=torch.bool)
        self._recorded = None
        if all(torch.equal(p, q) for p, q in zip(self.parameters, self.incumbent, strict=True)):
            return  # the challenger is the incumbent: its pass is the incumbent's
        with torch.random.fork_rng(devices=[]):
            _copy_into(self.parameters, self.incumbent)
            try:
                self._recorded = learner.loss_module(carrying(window, particles))
            finally:
                _copy_into(self.parameters, self.last)

    @torch.no_grad()
    def review(
        self,
        learner: OnlineLearner,
        window: TensorDictBase,
        particles: TensorDictBase | None,
        output: TensorDictBase,
        window_index: int,
    ) -> TensorDictBase | None:
        """Score the challenger (``output``) against the incumbent on ``window``, decide, and
        return the incumbent's output to record (``None`` while the two are the same)."""
        recorded, self._recorded = self._recorded, None
        if recorded is None:
            return None
        gain = member_evidence(output, self.members) - member_evidence(recorded, self.members)
        gain = gain.to(self.sums)
        self.statistic = self._test(gain)
        enough = _effective_windows(self.sums) >= self.min_windows
        lost = ~torch.isfinite(gain)  # a challenger whose evidence is not finite loses at once
        self._promoted = enough & ~lost & (self.statistic > self.threshold)
        self._reset = lost | (enough & (self.statistic < -self.threshold))
        self._incumbent_store().keep(self._promoted)
        decided = self._promoted | self._reset
        self.sums = torch.where(decided, torch.zeros_like(self.sums), self.sums)
        factor = torch.where(self._promoted, self.grow, torch.where(self._reset, self.shrink, 1.0))
        self.scale = (self.scale * factor).clamp(max=1.0)
        return recorded

    @torch.no_grad()
    def after_step(self, learner: OnlineLearner, window_index: int) -> None:
        """Scale each member's step; a member reset this window goes back to the incumbent."""
        for parameter, last in zip(self.parameters, self.last, strict=True):
            scale = member_rows(self.scale, parameter, self.ensemble)
            parameter.copy_(torch.where(scale == 1.0, parameter, last + scale * (parameter - last)))
        if bool(self._reset.any()):
            self._incumbent_store().restore(self._reset)
        for parameter, last in zip(self.parameters, self.last, strict=True):
            last.copy_(parameter)

    def metrics(self, learner: OnlineLearner, window_index: int) -> dict[str, float]:
        """The members' shares promoted and reset at this window, and their mean discounted
        gain (nats a window, NaN right after a decision), test statistic and step scale."""
        return {
            "gate_promoted": self._promoted.float().mean().item(),
            "gate_reset": self._reset.float().mean().item(),
            "gate_gain": _discounted_mean(self.sums).nanmean().item(),
            "gate_statistic": self.statistic.mean().item(),
            "gate_step_scale": self.scale.mean().item(),
        }

    def setup(self) -> dict[str, Any]:
        """The gate's settings: a resume must use the same."""
        keys = ("threshold", "discount", "min_windows", "shrink", "grow")
        return {"gate": {key: getattr(self, key) for key in keys}}

    def state_dict(self) -> dict[str, Any]:
        """The incumbent, its moments, the test's sums and the step scales, for checkpoints."""
        return {
            "incumbent": self._incumbent_store().state_dict(),
            "sums": self.sums.clone(),
            "scale": self.scale.clone(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict`."""
        self._incumbent_store().load_state_dict(state["incumbent"])
        self.sums, self.scale = state["sums"].clone(), state["scale"].clone()

    def _test(self, gain: torch.Tensor) -> torch.Tensor:
        """Add ``gain`` ``(E,)`` to the discounted sums; the ``t`` statistic of their mean."""
        finite = torch.nan_to_num(gain, nan=0.0, posinf=0.0, neginf=0.0)
        decay = torch.tensor([self.discount, self.discount, self.discount, self.discount**2])[:, None]
        self.sums = decay * self.sums + torch.stack(
            [torch.ones_like(finite), finite, finite**2, torch.ones_like(finite)]
        )
        mean, windows = _discounted_mean(self.sums), _effective_windows(self.sums)
        spread = (self.sums[2] / self.sums[0] - mean**2).clamp(min=0.0)
        variance = torch.where(windows > 1, spread * windows / (windows - 1).clamp(min=1e-12), spread)
        error = (variance / windows).sqrt()
        signed = torch.where(mean == 0, torch.zeros_like(mean), mean.sign() * torch.inf)
        return torch.where(error > 0, mean / error, signed)

    @property
    def incumbent(self) -> list[torch.Tensor]:
        """The incumbent's parameters, in the order of the learner's."""
        return self._incumbent_store().kept_parameters

    def _incumbent_store(self) -> BestMembers:
        if self.kept is None:
            raise RuntimeError("EvidenceGate is not attached to a learner")
        return self.kept


_RANGES = {
    "threshold": ">= 0",
    "discount": "in [0, 1)",
    "min_windows": ">= 1",
    "shrink": "in (0, 1)",
    "grow": ">= 1",
}


def _discounted_mean(sums: torch.Tensor) -> torch.Tensor:
    return sums[1] / sums[0]


def _effective_windows(sums: torch.Tensor) -> torch.Tensor:
    """``(sum w)^2 / sum w^2`` (0 before any window)."""
    return torch.where(sums[3] > 0, sums[0] ** 2 / sums[3].clamp(min=1e-30), torch.zeros_like(sums[0]))


def _copy_into(parameters: list[torch.nn.Parameter], values: list[torch.Tensor]) -> None:
    for parameter, value in zip(parameters, values, strict=True):
        parameter.copy_(value)
