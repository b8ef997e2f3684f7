"""The evidence gate (:mod:`oldpf_td.addons.gate`) on a loss whose steps can be worked out by
hand, then on a real filter: a challenger that never earns its place leaves the frozen filter."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from oldpf_td.addons.gate import EvidenceGate, member_evidence
from oldpf_td.modules.nfdpf import nf_dpf
from oldpf_td.modules.priors import GaussianPrior
from oldpf_td.online import AfterEachStep, LearningOptions, OnlineLearner


class _Quadratic(nn.Module):
    """Member ``e``'s loss ``c_e (theta_e - m)^2`` (``m`` the window's mean observation), its
    window log-evidence minus that, and its estimate ``theta_e`` at every step."""

    def __init__(self, curvature: list[float]) -> None:
        super().__init__()
        self.theta = nn.Parameter(torch.zeros(len(curvature)))
        self.curvature = torch.tensor(curvature)

    def forward(self, window: TensorDict) -> TensorDict:
        batch, length = window.batch_size  # one stream per member
        per_member = self.curvature * (self.theta - window.get("observation").mean()).square()
        return TensorDict(
            {
                "loss_q": per_member.sum(),
                "estimate": self.theta.detach().clone()[:, None, None].expand(batch, length, 1),
                "log_evidence": -per_member.detach()[:, None].expand(batch, length) / length,
                "ess_mean": torch.tensor(1.0),
                "resampling_rate": torch.tensor(0.0),
                "particles": TensorDict(
                    {"x": torch.zeros(batch, 1, 1), "log_weight": torch.zeros(batch, 1)}, [batch, 1]
                ),
            },
            batch_size=[],
        )


def _placeholder_filter() -> nn.Module:
    return nf_dpf(1, 1, GaussianPrior(torch.zeros(1), torch.eye(1)), num_particles=2, hidden=(2,))


def _stream(members: int, windows: int) -> TensorDict:
    return TensorDict(
        {"observation": torch.ones(members, 5 * windows, 1), "state": torch.zeros(members, 5 * windows, 1)},
        [members, 5 * windows],
    )


def test_promotions_resets_and_scales_as_worked_out_by_hand() -> None:
    """SGD at rate 1.5, threshold 0, no discount. Member 0, ``(theta - 1)^2``: its first step
    overshoots (``0 -> 3``); on window 1 the challenger's evidence is -4 against the
    incumbent's -1, so it is reset (to 0) and its scale halves; its next step reaches 1.5,
    which beats 0 on window 3 and is promoted. Member 1 (curvature 0.1) never overshoots: each
    step is promoted. The recorded estimate of a window is the incumbent's before the
    window's decision."""
    loss = _Quadratic([1.0, 0.1])
    gate = EvidenceGate(threshold=0.0, discount=0.0, min_windows=1)
    thetas = []
    learner = OnlineLearner(
        _placeholder_filter(),
        "quadratic",
        torch.optim.SGD(loss.parameters(), lr=1.5),
        window_length=5,
        loss_module=loss,
        options=LearningOptions(ensemble_size=2),
        plugins=[gate, AfterEachStep(lambda lr, i: thetas.append(loss.theta.detach().clone()))],
    )
    run = learner.run(_stream(2, 4))
    assert [m["gate_reset"] for m in run.metrics] == [0.0, 0.5, 0.0, 0.0]
    assert [m["gate_promoted"] for m in run.metrics] == [0.0, 0.5, 0.5, 1.0]
    assert [t[0].item() for t in thetas] == pytest.approx([3.0, 0.0, 1.5, 0.0])
    assert [t[1].item() for t in thetas] == pytest.approx([1 - 0.7**k for k in range(1, 5)])
    assert gate.incumbent[0].tolist() == pytest.approx([1.5, 1 - 0.7**3])
    assert gate.scale.tolist() == [1.0, 1.0]
    recorded = run.errors[:, ::5]  # |estimate|: the recorded theta of each window
    torch.testing.assert_close(recorded[0], torch.zeros(4))
    torch.testing.assert_close(recorded[1], torch.tensor([0.0, 0.0, 0.3, 0.51]))


def test_the_test_waits_for_enough_windows_and_its_statistic_is_the_weighted_t() -> None:
    """Discount 0.5 never reaches 3 effective windows (``(sum w)^2 / sum w^2 -> 3``), so with
    ``min_windows=3`` the incumbent stays at the start while the challenger learns; the test's
    statistic is the weighted mean gain over its standard error, worked out here from the gains
    ``0.1 (1 - 0.49^k)`` of the challengers ``theta_k = 1 - 0.7^k`` against ``theta = 0``."""
    loss = _Quadratic([0.1])
    gate = EvidenceGate(threshold=0.0, discount=0.5, min_windows=3)
    learner = OnlineLearner(
        _placeholder_filter(),
        "quadratic",
        torch.optim.SGD(loss.parameters(), lr=1.5),
        window_length=5,
        loss_module=loss,
        plugins=[gate],
    )
    run = learner.run(_stream(1, 4))
    assert all(m["gate_promoted"] == 0.0 and m["gate_reset"] == 0.0 for m in run.metrics)
    assert gate.incumbent[0].item() == 0.0 and loss.theta.item() == pytest.approx(1 - 0.7**4)
    torch.testing.assert_close(run.errors, torch.zeros(1, 20))  # the incumbent's estimates
    gains = torch.tensor([0.1 * (1 - 0.49**k) for k in (1, 2, 3)], dtype=torch.float64)
    weights = torch.tensor([0.25, 0.5, 1.0], dtype=torch.float64)
    mean = (weights * gains).sum() / weights.sum()
    windows = weights.sum() ** 2 / weights.square().sum()
    variance = ((weights * gains.square()).sum() / weights.sum() - mean**2) * windows / (windows - 1)
    assert gate.statistic.item() == pytest.approx((mean / (variance / windows).sqrt()).item(), rel=1e-4)
    assert run.metrics[-1]["gate_gain"] == pytest.approx(mean.item(), rel=1e-5)


def test_a_reset_gives_back_the_optimiser_moments() -> None:
    """Adam's moments of a reset member are the incumbent's (before its first step: zero)."""
    loss = _Quadratic([1.0])
    optimizer = torch.optim.Adam(loss.parameters(), lr=5.0)  # the first step, 0 -> 5, overshoots
    learner = OnlineLearner(
        _placeholder_filter(),
        "quadratic",
        optimizer,
        window_length=5,
        loss_module=loss,
        plugins=[EvidenceGate(threshold=0.0, discount=0.0, min_windows=1)],
    )
    run = learner.run(_stream(1, 2))
    assert run.metrics[1]["gate_reset"] == 1.0 and loss.theta.item() == 0.0
    state = optimizer.state[loss.theta]
    assert torch.equal(state["exp_avg"], torch.zeros(1)) and torch.equal(state["exp_avg_sq"], torch.zeros(1))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_challenger_that_never_earns_its_place_leaves_the_frozen_filter(seed: int) -> None:
    """A real filter learning at an absurd rate: every challenger loses on its next window and
    is reset, so the recorded evidence is the frozen filter's on every window, to the bit (the
    gate's passes restore the random state)."""

    def make() -> nn.Module:
        torch.manual_seed(0)
        return nf_dpf(2, 2, GaussianPrior(torch.zeros(2), torch.eye(2)), num_particles=32, hidden=(8,))

    walk = torch.randn(2, 60, 2, generator=torch.Generator().manual_seed(seed)).cumsum(1) * 0.3
    stream = TensorDict({"observation": walk}, [2, 60])  # seeded: not the global state other tests leave
    pf = make()
    torch.manual_seed(1)
    gate = EvidenceGate(threshold=1.0, discount=0.0, min_windows=1)
    run = OnlineLearner(pf, "ol_dpf", torch.optim.SGD(pf.parameters(), lr=0.1), plugins=[gate]).run(stream)
    frozen_learner = OnlineLearner(make(), "pretrained")
    torch.manual_seed(1)
    frozen = frozen_learner.run(stream)
    assert sum(m["gate_reset"] for m in run.metrics) >= 2
    assert all(m["gate_promoted"] == 0.0 for m in run.metrics)
    assert torch.equal(run.evidence, frozen.evidence)


def test_member_evidence_and_bad_settings_are_refused_by_name() -> None:
    with pytest.raises(KeyError, match="needs the loss output's 'log_evidence'"):
        member_evidence(TensorDict({"loss_a": torch.tensor(2.0)}, []), 1)
    with pytest.raises(ValueError, match="3 streams do not split into 2 members"):
        member_evidence(TensorDict({"log_evidence": torch.zeros(3, 4)}, []), 2)
    settings = (("threshold", -1.0), ("discount", 1.0), ("min_windows", 0.5), ("shrink", 1.0), ("grow", 0.5))
    for name, value in settings:
        with pytest.raises(ValueError, match=f"gate.{name}: got"):
            EvidenceGate(**{name: value})
