"""The converged pre-training profile: teacher-forced likelihood, validation, guard, schedule."""

from __future__ import annotations

import pytest
import torch
from test_training import A_TRUE, C_ONLINE, _linear_filter, _linear_params
from torch import nn

from oldpf_td.data.lgssm import simulate_lgssm
from oldpf_td.modules.filter import build_filter
from oldpf_td.modules.linear_gaussian import known_linear_gaussian
from oldpf_td.objectives import ComponentLikelihoodLoss
from oldpf_td.offline import pretrain
from oldpf_td.offline_profile import ConvergedOptions, MemberStepScale, PretrainReport
from oldpf_td.optim import make_optimizer

pytestmark = pytest.mark.usefixtures("single_thread")


def _data(trajectories: int, steps: int, seed: int = 0):
    return simulate_lgssm(
        _linear_params(), trajectories, steps, generator=torch.Generator().manual_seed(seed)
    )


def test_component_likelihood_is_the_exact_gaussian_log_density(lgssm):
    params = lgssm(3, 2)
    dynamics, measurement, prior = known_linear_gaussian(params)
    pf = build_filter(dynamics=dynamics, measurement=measurement, prior=prior, num_particles=4).double()
    data = simulate_lgssm(params, 6, 9, generator=torch.Generator().manual_seed(1))
    x, y = data["state"], data["observation"]
    normal = torch.distributions.MultivariateNormal
    transition = normal(x[:, :-1] @ params.transition.T, params.transition_cov)
    emission = normal(x[:, 1:] @ params.emission.T, params.emission_cov)
    expected = -(transition.log_prob(x[:, 1:]) + emission.log_prob(y[:, 1:])).mean()
    got = ComponentLikelihoodLoss(pf)(data)["loss_likelihood"]
    torch.testing.assert_close(got, expected, rtol=1e-10, atol=1e-10)


def test_likelihood_pretraining_recovers_the_true_matrices():
    # Maximum likelihood from 300 x 19 labelled steps: the standard error of each entry of A
    # and C is about 0.02, so 0.1 is 5 standard errors; the start (C = 0.5 I) is 1.5 away.
    torch.manual_seed(0)
    pf = _linear_filter(0, C=0.5 * torch.eye(2))
    losses = pretrain(
        pf,
        _data(300, 20),
        make_optimizer(pf.parameters(), "adam", lr=0.05),
        epochs=10,
        batch_size=30,
        objective="likelihood",
    )
    A = pf.step.module["propose"].dynamics.mean_map.layer.weight.detach()
    C = pf.step.module["likelihood"].measurement.mean_map.layer.weight.detach()
    assert (A - A_TRUE).abs().max() < 0.1 and (C - C_ONLINE).abs().max() < 0.1, (A, C)
    assert losses[-1] < losses[0]


def _profile_run(lr: float, options: ConvergedOptions | None, seed: int = 0, name: str = "adam", **kernel):
    torch.manual_seed(seed)
    pf = _linear_filter(0, C=0.5 * torch.eye(2))
    optimizer = make_optimizer(pf.parameters(), name, lr=lr, **kernel)
    report = PretrainReport()
    validation = _data(20, 20, seed=9)
    pretrain(
        pf,
        _data(100, 20),
        optimizer,
        epochs=10,
        batch_size=10,
        objective="likelihood",
        converged=options,
        validation=validation if options else None,
        report=report,
        generator=torch.Generator().manual_seed(seed),
    )
    final = ComponentLikelihoodLoss(pf)(validation)["loss_likelihood"].item()
    return final, report, optimizer


@pytest.mark.parametrize("name", ["adam", "adamw"])
def test_the_fused_optimiser_takes_the_multi_tensor_step_to_float_tolerance(name):
    # 100 steps of the whole profile (schedule, validation, clip, guard) on the likelihood loss,
    # which draws nothing at random: the two kernels differ only in rounding, about 1e-7 of a
    # parameter a step, so 1e-4 leaves room while a missed weight decay (0.05 * 0.01 of a
    # parameter a step, 5e-2 over the run) or bias correction would fail.
    options = ConvergedOptions(validate_every=10)
    runs = {fused: _profile_run(0.05, options, name=name, fused=fused) for fused in (False, True)}
    (_, report, multi_tensor), (_, fused_report, fused) = runs[False], runs[True]
    assert fused.defaults["fused"] and not multi_tensor.defaults["fused"]
    assert fused_report.chosen_steps == report.chosen_steps
    for p, q in zip(multi_tensor.param_groups[0]["params"], fused.param_groups[0]["params"], strict=True):
        torch.testing.assert_close(q, p, rtol=1e-4, atol=1e-6)


def test_parameters_end_at_the_lowest_validation_loss():
    # The likelihood loss draws nothing at random, so the validation loss of the final
    # parameters must equal the lowest one recorded, exactly.
    options = ConvergedOptions(validate_every=7, guard_factor=None, clip_factor=None)
    final, report, optimizer = _profile_run(0.3, options)
    recorded = [sum(losses) for _, losses in report.validation]
    assert final == pytest.approx(min(recorded), rel=1e-6)
    assert report.chosen_steps == [report.validation[recorded.index(min(recorded))][0]]
    assert optimizer.param_groups[0]["lr"] == 0.3  # the schedule's rate is put back for online use


def test_guard_restores_a_blown_up_member_and_the_run_ends_at_the_optimum():
    # At Adam's rate 3 the likelihood of (A, C) blows up along the way; the guard restores the
    # best parameters and halves the rate each time it does, and the run ends at the loss of a
    # well-tuned run (rate 0.05), below the same run without the profile.
    unguarded, _, _ = _profile_run(3.0, None)
    options = ConvergedOptions(validate_every=5, guard_factor=2.0, clip_factor=None)
    guarded, report, _ = _profile_run(3.0, options)
    tuned, _, _ = _profile_run(0.05, ConvergedOptions(guard_factor=None, clip_factor=None))
    start, _, _ = _profile_run(1e-12, None)
    assert report.restores, "the guard never fired: the test has no power"
    assert guarded < unguarded < start, (guarded, unguarded, start)
    assert guarded - tuned < 1e-2 * (start - tuned), (guarded, tuned)


def test_the_profile_keeps_ensemble_members_independent():
    """Perturbing member 1's trajectories must not change member 0's parameters, with the
    validation choice, the guard (per-member step scale) and the adaptive clip on."""
    from test_training import _nf_filter

    from oldpf_td.data.lgssm import lgssm_params

    members = 2
    data = simulate_lgssm(
        lgssm_params(2, "pretrain", "paper"), members * 10, 5, generator=torch.Generator().manual_seed(0)
    )
    perturbed = data.clone()
    perturbed["observation"][10:] += 3.0
    options = ConvergedOptions(validation_fraction=0.2, validate_every=2, guard_factor=1.5, clip_factor=1.0)

    def train(trajectories):
        torch.manual_seed(2)
        pf = _nf_filter(seed=0, ensemble_size=members, num_particles=8)
        optimizer = make_optimizer(pf.parameters(), "adamw", lr=0.05)
        rows = torch.arange(20).reshape(2, 10)
        pretrain(
            pf,
            trajectories[rows[:, :8].reshape(-1)],
            optimizer,
            epochs=3,
            batch_size=4,
            ensemble_size=members,
            objective="likelihood",
            converged=options,
            validation=trajectories[rows[:, 8:].reshape(-1)],
            generator=torch.Generator().manual_seed(0),
        )
        return dict(pf.named_parameters())

    reference, changed = train(data), train(perturbed)
    leaked = [n for n, p in reference.items() if not torch.equal(p[0], changed[n][0])]
    assert not leaked, f"member 1's data changed member 0's parameters: {leaked}"
    assert any(not torch.equal(p[1], changed[n][1]) for n, p in reference.items())


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("validation_fraction", 1.0),
        ("validate_every", 0),
        ("min_lr_ratio", 0.0),
        ("clip_factor", -1.0),
        ("guard_factor", 1.0),
    ],
)
def test_converged_options_refuse_bad_values(field, value):
    with pytest.raises(ValueError, match=field):
        ConvergedOptions(**{field: value})


def test_the_profile_needs_a_validation_set():
    pf = _linear_filter(0)
    with pytest.raises(ValueError, match="validation"):
        pretrain(pf, _data(10, 5), make_optimizer(pf.parameters()), converged=ConvergedOptions())


@pytest.mark.parametrize("members", [1, 3])
def test_member_step_scale_moves_each_member_by_its_factor(members):
    """``p0 + s (p1 - p0)`` with ``p1`` the unscaled Adam step, taken on a copy: one filter (one
    factor, the multi-tensor path) and an ensemble (a factor per member)."""
    torch.manual_seed(0)
    shapes = [(members, 4, 3), (members, 3)] if members > 1 else [(4, 3), (3,)]
    params = [nn.Parameter(torch.randn(shape)) for shape in shapes]
    copies = [nn.Parameter(p.detach().clone()) for p in params]
    scale = MemberStepScale(params, members)
    scale.factors = torch.linspace(0.25, 0.75, members, dtype=torch.float64)
    optimizers = [torch.optim.AdamW(group, lr=0.1) for group in (params, copies)]
    for p, q in zip(params, copies, strict=True):
        p.grad = torch.randn(p.shape)
        q.grad = p.grad.clone()
    before = [p.detach().clone() for p in params]
    scale.step(optimizers[0])
    optimizers[1].step()
    for p, p0, p1 in zip(params, before, copies, strict=True):
        s = scale.factors.float()
        s = s.reshape(-1, *([1] * (p.dim() - 1))) if members > 1 else s.reshape(())
        torch.testing.assert_close(p.detach(), p0 + s * (p1.detach() - p0), rtol=0, atol=1e-7)
        assert not torch.equal(p.detach(), p1.detach())


def _guard_on(losses: list[list[float]]) -> list[tuple[int, int]]:
    """The guard's restores when the members' per-step losses are ``losses`` (no validation
    pass after step 0, an SGD step of rate 0 so that only the guard's bookkeeping acts)."""
    from oldpf_td.offline import _Profile

    members = len(losses[0])
    weight = nn.Parameter(torch.zeros(members, 1))
    optimizer = torch.optim.SGD([weight], lr=0.0)
    options = ConvergedOptions(validate_every=10_000, clip_factor=None, guard_factor=4.0)
    report = PretrainReport()

    class _Validation(nn.Module):
        def forward(self, _):
            return {"loss_per_member": torch.zeros(members)}

    profile = _Profile(options, torch.zeros(1), _Validation(), [weight], optimizer, members, report)
    for step, step_losses in enumerate(losses):
        weight.grad = torch.zeros_like(weight)
        profile.step(step, torch.tensor(step_losses))
    return report.restores


def test_the_guard_leaves_a_noisy_plateau_alone_and_restores_a_blow_up():
    # Member 0 sits on a plateau whose minibatch losses wander by about 0.1 and fall by 0.05 in
    # all: a guard that compares a rise with the fall alone (0 at the first step) restores it
    # at its first rise and halves its step each time, until it no longer learns. Member 1
    # falls from 10 to 2, then blows up to 40 (more than 3 times its fall above its lowest).
    plateau = [10.0, 10.1, 9.98, 10.06, 9.95, 10.04, 9.99, 10.08, 9.97, 10.02]
    falling = [10.0, 8.0, 6.0, 5.0, 4.0, 3.0, 2.5, 2.0, 40.0, 2.2]
    restores = _guard_on([list(pair) for pair in zip(plateau, falling, strict=True)])
    assert restores == [(8, 1)]
