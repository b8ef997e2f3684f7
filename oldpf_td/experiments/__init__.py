"""The paper's experiments, built on the library and nothing else.

Each task (``tasks/``: its simulator and models; the registry in :mod:`.registry`), the filters
built from a config (:mod:`.filters_from_config`), a run's pre-training (:mod:`.run_pretraining`),
the online methods over it (:mod:`.runner`), the baselines beside them, the reports, the
reproduction of the paper's tables and the command line. The library (``oldpf_td`` outside this
package) imports nothing from here (``tests/test_layers.py``).

>>> from oldpf_td.experiments import task_names
>>> task_names()
('tracking', 'lgssm')
"""

from __future__ import annotations

from oldpf_td._exports import lazy_exports

_EXPORTS = {
    **dict.fromkeys(["ExperimentData", "Task"], "oldpf_td.experiments.task_types"),
    **dict.fromkeys(["get_task", "register_task", "task_names"], "oldpf_td.experiments.registry"),
    "run_experiment": "oldpf_td.experiments.runner",
    **dict.fromkeys(
        ["simulate_tracking", "tracking_params"], "oldpf_td.experiments.tasks.tracking.simulator"
    ),
}

__getattr__, __dir__, __all__ = lazy_exports(__name__, _EXPORTS)
