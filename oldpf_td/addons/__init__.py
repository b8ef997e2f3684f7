"""The research add-ons: what the experiments put around the core filter and learner.

Nothing in the core online loop (:mod:`oldpf_td.online`) imports this package; the add-ons
that act during online learning plug into :class:`~oldpf_td.online.OnlineLearner` through
its ``plugins=`` protocol:

- :class:`~oldpf_td.addons.anchor.ParameterAnchor` (:mod:`oldpf_td.addons.anchor`): pull the
  learned parameters toward their pre-trained values after each step;
- :class:`~oldpf_td.addons.replay.SupervisedReplay` (:mod:`oldpf_td.addons.replay`): add a
  supervised loss on labelled pre-training trajectories
  (:class:`~oldpf_td.addons.replay.PretrainReplay`) to each step;
- :class:`~oldpf_td.addons.gate.EvidenceGate` (:mod:`oldpf_td.addons.gate`): filter with an
  incumbent and promote the learning challenger only on held-out evidence;
- :class:`~oldpf_td.addons.inflation.WidthSearch` (:mod:`oldpf_td.addons.inflation`): choose
  the dynamics noise's width online by the recent evidence.

The others are used beside the learner:

- :mod:`oldpf_td.addons.best_members`: each ensemble member's best parameters so far
  (pre-training);
- :mod:`oldpf_td.addons.multistart`: one learner from several starts of a physical constant;
- :mod:`oldpf_td.addons.selection`: causal choice among candidate filters by their ELBO.

>>> from oldpf_td.addons import ParameterAnchor
>>> ParameterAnchor(0.1).setup()
{'anchor_rate': 0.1}
"""

from __future__ import annotations

from oldpf_td._exports import lazy_exports

_EXPORTS = {
    "ParameterAnchor": "oldpf_td.addons.anchor",
    **dict.fromkeys(["EvidenceGate", "member_evidence"], "oldpf_td.addons.gate"),
    **dict.fromkeys(["PretrainReplay", "SupervisedReplay"], "oldpf_td.addons.replay"),
    "WidthSearch": "oldpf_td.addons.inflation",
}

__getattr__, __dir__, __all__ = lazy_exports(__name__, _EXPORTS)
