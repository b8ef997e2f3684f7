"""Sparse labels and semi-supervised online learning (oldpf_td.data.labels, SemiSupervisedLoss, semi)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from tensordict import TensorDict

from oldpf_td.data.labels import label_mask, labelled_rows, with_labels
from oldpf_td.data.windows import load_stream, save_stream
from oldpf_td.envs import StreamEnv
from oldpf_td.experiments.runner import run_experiment
from oldpf_td.modules.nfdpf import nf_dpf
from oldpf_td.modules.priors import GaussianPrior
from oldpf_td.objectives import OnlineELBOLoss, SemiSupervisedLoss

pytestmark = pytest.mark.usefixtures("single_thread")
CONFIGS = Path(__file__).resolve().parents[1] / "configs"
TINY = [
    "steps=40",
    "pretrain.trajectories=20",
    "pretrain.length=10",
    "num_particles=20",
    "runtime.progress=false",
]


def _filter(seed: int = 0):
    torch.manual_seed(seed)
    return nf_dpf(2, 2, GaussianPrior(torch.zeros(2), torch.eye(2)), num_particles=16, hidden=(8,))


def _window(labelled: list[int], steps: int = 6):
    torch.manual_seed(1)
    state = torch.randn(3, steps, 2)
    observation = state + 0.3 * torch.randn(3, steps, 2)
    label = torch.full_like(state, math.nan)
    label[:, labelled] = state[:, labelled]
    return TensorDict({"observation": observation, "state": label}, [3, steps]), state


def test_the_semi_loss_is_the_elbo_plus_the_gaussian_score_of_the_labelled_steps():
    """Against a brute-force sum over the labelled rows, on the same filter pass."""
    pf = _filter()
    window, state = _window([1, 4])
    scale, weight = torch.tensor([0.5, 2.0]), 3.0
    torch.manual_seed(7)
    semi = SemiSupervisedLoss(pf, label_scale=scale, weight=weight)(window)
    torch.manual_seed(7)
    elbo = OnlineELBOLoss(pf)(window)
    torch.testing.assert_close(semi["loss_elbo"], elbo["loss_elbo"])
    expected = 0.0
    for b in range(3):
        for t in (1, 4):
            residual = (semi["estimate"][b, t] - state[b, t]) / scale
            expected += 0.5 * weight * residual.square().sum().item()
    assert semi["loss_labels"].item() == pytest.approx(expected / 3, rel=1e-5)
    assert semi["labelled_steps"].item() == 6
    semi["loss_labels"].backward()  # the labels' gradient reaches the filter's parameters
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in pf.parameters())


def test_the_robust_score_is_the_pseudo_huber_sum_and_its_gradient_is_bounded():
    """Against a brute-force sum; far from the labels the gradient per coordinate tends to
    ``weight / label_scale`` (over the streams), where the Gaussian score's grows with the error."""
    pf = _filter()
    window, state = _window([1, 4])
    scale, weight = torch.tensor([0.5, 2.0]), 3.0
    torch.manual_seed(7)
    robust = SemiSupervisedLoss(pf, label_scale=scale, weight=weight, score="robust")(window)
    expected = 0.0
    for b in range(3):
        for t in (1, 4):
            residual = (robust["estimate"][b, t] - state[b, t]) / scale
            expected += weight * (torch.sqrt(1 + residual.square()) - 1).sum().item()
    assert robust["loss_labels"].item() == pytest.approx(expected / 3, rel=1e-5)
    far = window.clone()
    far["state"] = far["state"] + 1e4  # every label 10,000 units away
    estimate = torch.zeros(3, 6, 2, requires_grad=True)
    for score, bound in (("robust", True), ("gaussian", False)):
        loss = SemiSupervisedLoss(pf, label_scale=scale, weight=weight, score=score)
        (grad,) = torch.autograd.grad(
            loss._extra_losses(far, {"estimate": estimate}, 1)["loss_labels"], estimate
        )
        labelled_grad = grad[:, [1, 4]].abs()
        limit = weight / scale / 3
        if bound:
            torch.testing.assert_close(labelled_grad, limit.expand_as(labelled_grad), rtol=1e-4, atol=0)
        else:
            assert bool((labelled_grad > 1e3 * limit).all())
    with pytest.raises(ValueError, match=r"score: expected one of \['gaussian', 'robust'\]"):
        SemiSupervisedLoss(pf, label_scale=1.0, score="huber")


def test_a_window_without_labels_is_a_pure_elbo_step_and_bad_labels_are_refused():
    pf = _filter()
    window, _ = _window([])
    out = SemiSupervisedLoss(pf, label_scale=1.0)(window)
    assert out["loss_labels"].item() == 0.0 and out["labelled_steps"].item() == 0
    partial = window.clone()
    partial["state"][1, 2, 0] = 0.5
    with pytest.raises(ValueError, match=r"row \(b, t\) = \(1, 2\) is partly NaN"):
        SemiSupervisedLoss(pf, label_scale=1.0)(partial)
    with pytest.raises(ValueError, match="label_scale: expected 2 values"):
        SemiSupervisedLoss(pf, label_scale=torch.ones(3))
    with pytest.raises(ValueError, match="weight: expected a positive number"):
        SemiSupervisedLoss(pf, label_scale=1.0, weight=0.0)


def test_label_masks_by_rate_fraction_and_burst():
    assert label_mask(2, 12, every=4).nonzero()[:, 1].tolist() == [3, 7, 11, 3, 7, 11]
    bursts = label_mask(1, 10, burst=(2, 5))[0].nonzero().flatten().tolist()
    assert bursts == [3, 4, 8, 9]
    mask = label_mask(50, 1000, fraction=0.01, generator=torch.Generator().manual_seed(0))
    # Binomial(50,000, 0.01): mean 500, sd 22; six standard deviations either side.
    assert abs(mask.sum().item() - 500) < 6 * 22
    assert label_mask(1, 5, fraction=0.0).sum() == 0 and label_mask(1, 5, fraction=1.0).all()
    with pytest.raises(ValueError, match="exactly one of every, fraction, burst"):
        label_mask(1, 5)
    with pytest.raises(ValueError, match="fraction: expected a probability"):
        label_mask(1, 5, fraction=1.5)


def test_a_per_coordinate_mask_labels_part_of_a_row():
    state = torch.tensor([[[1.0, math.nan], [math.nan, math.nan]]])
    mask = torch.tensor([[[True, False], [False, False]]])
    assert labelled_rows(state, mask).tolist() == [[True, False]]
    with pytest.raises(ValueError, match="NaN where coordinate_mask marks it labelled"):
        labelled_rows(state, torch.ones_like(mask))


def test_every_loader_and_the_env_take_sparse_labels_and_name_a_partly_nan_row(tmp_path):
    stream = TensorDict({"observation": torch.randn(1, 6, 2), "state": torch.randn(1, 6, 3)}, [1, 6])
    sparse = with_labels(stream, torch.tensor([[True, False, False, True, False, False]]), "state")
    save_stream(sparse, tmp_path / "s.pt")
    table = torch.cat([sparse["observation"], sparse["state"]], -1)[0].numpy()
    np.save(tmp_path / "s.npy", table)
    np.savetxt(tmp_path / "s.csv", table, delimiter=",")
    for name in ("s.pt", "s.npy", "s.csv"):
        loaded = load_stream(tmp_path / name, obs_dim=2, state_dim=3)
        assert labelled_rows(loaded["state"]).tolist() == [[True, False, False, True, False, False]], name
        torch.testing.assert_close(loaded["state"][0, 3], stream["state"][0, 3])
    assert StreamEnv(sparse).has_state
    table[2, 3] = 0.0  # a state row that is partly NaN
    np.save(tmp_path / "bad.npy", table)
    with pytest.raises(ValueError, match=r"bad.npy: 'state'.*row \(b, t\) = \(0, 2\) is partly NaN"):
        load_stream(tmp_path / "bad.npy", state_dim=3)
    bad = sparse.clone()
    bad["state"][0, 2, 0] = 0.0
    with pytest.raises(ValueError, match=r"stream 'state'.*\(0, 2\) is partly NaN"):
        StreamEnv(bad)


def _run(overrides: list[str]):
    with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"):
        cfg = compose("online_lgssm", overrides=[*TINY, "experiment.d=2", "logger=none", *overrides])
    return run_experiment(cfg)


def test_semi_with_no_labels_is_ol_dpf_and_with_labels_it_differs():
    """p = 0: the same draws and the same updates as ol_dpf, to the bit; labels change the run."""
    none = _run(["methods=[ol_dpf,semi]", "online.labels.fraction=0.0"])
    assert torch.equal(none["semi"]["errors"], none["ol_dpf"]["errors"])
    some = _run(["methods=[semi]", "online.labels.every=2"])
    assert not torch.equal(some["semi"]["errors"], none["ol_dpf"]["errors"])
    with pytest.raises(ValueError, match=r"needs exactly one of labels\.every"):
        _run(["methods=[semi]"])


def test_assimilate_conditions_the_cloud_on_the_labels_and_keeps_the_window_s_own_estimates():
    """With ``assimilate`` a label on the window's last step is the carried cloud; the outputs
    up to the first label are those of the plain loss (the same draws), after it they differ."""
    pf = _filter()
    window, state = _window([2, 5])
    scale = torch.tensor([0.5, 2.0])
    torch.manual_seed(7)
    plain = SemiSupervisedLoss(pf, label_scale=scale)(window)
    torch.manual_seed(7)
    conditioned = SemiSupervisedLoss(pf, label_scale=scale, assimilate=True)(window)
    assert torch.equal(conditioned["particles"]["x"], state[:, 5, None, :].expand(3, 16, 2))
    assert torch.equal(conditioned["estimate"][:, :3], plain["estimate"][:, :3])
    assert not torch.allclose(conditioned["estimate"][:, 3], plain["estimate"][:, 3])
    assert torch.equal(conditioned["log_evidence"][:, :3], plain["log_evidence"][:, :3])
    with pytest.raises(ValueError, match="assimilate: expected True or False, got 1"):
        SemiSupervisedLoss(pf, label_scale=scale, assimilate=1)


def test_labels_assimilate_in_the_config_changes_the_semi_run():
    plain = _run(["methods=[semi]", "online.labels.every=5"])
    conditioned = _run(["methods=[semi]", "online.labels.every=5", "online.labels.assimilate=true"])
    assert not torch.equal(conditioned["semi"]["errors"], plain["semi"]["errors"])
