"""The research add-ons: what the experiments put around the core filter and learner.

Nothing in the core online loop (:mod:`oldpf_td.online`) imports this package; the add-ons
that act during online learning plug into :class:`~oldpf_td.online.OnlineLearner` through
its ``plugins=`` protocol.

- :mod:`oldpf_td.addons.replay`: labelled pre-training trajectories replayed online;
- :mod:`oldpf_td.addons.best_members`: each ensemble member's best parameters so far;
- :mod:`oldpf_td.addons.multistart`: one learner from several starts of a physical constant;
- :mod:`oldpf_td.addons.selection`: causal choice among candidate filters by their ELBO.
"""

from __future__ import annotations
