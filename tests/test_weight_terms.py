"""The weight-term summary of ``studies/weight_terms.py`` against hand-computed values."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import torch

SCRIPT = Path(__file__).resolve().parents[1] / "studies" / "weight_terms.py"


def _module():
    spec = importlib.util.spec_from_file_location("weight_terms", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_summary_medians_and_log_evidence_of_known_terms() -> None:
    """Three steps of one stream and two particles; the weights' terms are chosen so that each
    step's log mean weight is log((e^a + e^b) / 2) for known a, b."""
    weight_terms = _module()
    steps = []
    for shift in (0.0, -10.0, -100.0):
        steps.append(
            {
                "log_likelihood": torch.tensor([[1.0, 3.0]]),
                "log_transition": torch.tensor([[shift, shift]]),
                "log_proposal": torch.tensor([[0.0, 1.0]]),
            }
        )
    summary = weight_terms.summarise_terms(steps, num_particles=2)
    assert summary["log_likelihood"] == 2.0 and summary["log_proposal"] == 0.5
    assert summary["log_transition"] == -10.0  # the median of 0, -10, -100
    # log-weights (1 + shift, 2 + shift): the step's log-evidence is shift + log((e + e^2) / 2)
    base = math.log((math.e + math.e**2) / 2)
    assert math.isclose(summary["log_evidence_q0.5"], base - 10.0, rel_tol=1e-6)
    expected_q01 = torch.quantile(torch.tensor([base, base - 10.0, base - 100.0]), 0.01).item()
    assert math.isclose(summary["log_evidence_q0.01"], expected_q01, rel_tol=1e-6)


def test_record_terms_sees_every_step_of_a_run() -> None:
    from oldpf_td.data.lgssm import lgssm_params, simulate_lgssm
    from oldpf_td.modules.nfdpf import nf_dpf
    from oldpf_td.modules.priors import GaussianPrior
    from oldpf_td.online import OnlineLearner

    weight_terms = _module()
    torch.manual_seed(0)
    pf = nf_dpf(2, 2, GaussianPrior(torch.zeros(2), torch.eye(2)), num_particles=8, hidden=(4,))
    stream = simulate_lgssm(
        lgssm_params(2, "online", "code"), 2, 15, generator=torch.Generator().manual_seed(1)
    )
    steps = weight_terms.record_terms(
        pf, lambda: OnlineLearner(pf, "pretrained", window_length=5).run(stream)
    )
    assert len(steps) == 15
    assert set(steps[0]) == set(weight_terms.TERMS) and steps[0]["log_likelihood"].shape == (2, 8)
