"""An anchor to the pre-trained parameters during online learning, as a learner plug-in.

After each optimiser step :class:`ParameterAnchor` pulls every learned parameter a fixed
fraction of the way back to its value when the learner was made (the pre-trained one),
``p <- p + rate * (p0 - p)``: an interpolation between the free online run (rate 0) and the
frozen filter (rate 1). It plugs into :class:`~oldpf_td.online.OnlineLearner` (``plugins=``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import torch

if TYPE_CHECKING:
    from oldpf_td.online import OnlineLearner

__all__ = ["ParameterAnchor"]


class ParameterAnchor:
    """Pull the learned parameters toward their pre-trained values after each optimiser step.

    The anchors are the learner's parameters (its optimiser's) when the learner is made; they
    are saved in its checkpoints, and the rate is its set-up's ``anchor_rate``.

    Args:
        rate: the fraction of the way back, in ``[0, 1]``: 0 changes nothing, 1 keeps the
            pre-trained parameters.

    Raises:
        ValueError: for a rate outside ``[0, 1]``.

    >>> from tensordict import TensorDict
    >>> from oldpf_td import GaussianPrior, OnlineLearner, make_optimizer, nf_dpf
    >>> pf = nf_dpf(2, 2, GaussianPrior(torch.zeros(2), torch.eye(2)), num_particles=8, hidden=(4,))
    >>> before = [p.detach().clone() for p in pf.parameters()]
    >>> learner = OnlineLearner(pf, "ol_dpf", make_optimizer(pf.parameters()), plugins=[ParameterAnchor(1.0)])
    >>> _ = learner.run(TensorDict({"observation": torch.randn(2, 20, 2)}, [2, 20]))
    >>> all(torch.equal(a, p) for a, p in zip(before, pf.parameters()))  # pulled all the way back
    True
    """

    def __init__(self, rate: float) -> None:
        if not 0.0 <= rate <= 1.0:
            raise ValueError(f"anchor_rate must be in [0, 1], got {rate!r}")
        self.rate = float(rate)
        self.parameters: list[torch.nn.Parameter] = []
        self.anchors: list[torch.Tensor] = []

    def attach(self, learner: OnlineLearner) -> None:
        """Take the learner's parameters as they are now (none are kept at rate 0)."""
        self.parameters = list(learner.parameters) if self.rate > 0 else []
        self.anchors = [p.detach().clone() for p in self.parameters]

    @torch.no_grad()
    def after_step(self, learner: OnlineLearner, window_index: int) -> None:
        """Move each parameter ``rate`` of the way back to its anchor."""
        for parameter, anchor in zip(self.parameters, self.anchors, strict=True):
            parameter.lerp_(anchor, self.rate)

    def setup(self) -> dict[str, Any]:
        """``anchor_rate``: a resume must use the same rate."""
        return {"anchor_rate": self.rate}

    def state_dict(self) -> dict[str, list[torch.Tensor]]:
        """The anchors, for checkpoints."""
        return {"anchors": self.anchors}

    def load_state_dict(self, state: dict[str, list[torch.Tensor]]) -> None:
        """Restore :meth:`state_dict` into the anchors taken at :meth:`attach`."""
        for anchor, saved in zip(self.anchors, state["anchors"], strict=True):
            anchor.copy_(saved)
