"""The score-function gradient of the online ELBO against brute-force enumeration.

With the continuous noise fixed (one global seed), the expected window ELBO over the
ancestor draws is a finite sum over every ancestor assignment, ``sum_a p(a) log Z(a)``,
which autograd differentiates exactly. The resampler's scheme is replaced, on the
instance, by one that either replays a given assignment (enumeration) or draws
multinomially from its own generator, so the global random stream, and with it the
noise, is the same in every run.
"""

from __future__ import annotations

import itertools
import math

import pytest
import torch
from tensordict import TensorDict

from oldpf_td.modules.dynamics import FlowDynamics
from oldpf_td.modules.filter import build_filter
from oldpf_td.modules.maps import LinearMap
from oldpf_td.modules.measurement import GaussianMeasurement
from oldpf_td.modules.noise import FullGaussianNoise
from oldpf_td.modules.priors import GaussianPrior
from oldpf_td.modules.resampling import ANCESTOR_LOG_PROB_KEY, Resampler
from oldpf_td.objectives import OnlineELBOLoss
from oldpf_td.objectives.elbo import score_function_term

F64 = torch.float64
N, L, NOISE_SEED = 2, 3, 7
OBSERVATION = torch.tensor([[[0.3], [1.6], [-0.4]]], dtype=F64)


def _filter():
    eye = torch.eye(1, dtype=F64)
    dynamics = FlowDynamics(1, LinearMap(1, 1, 0.9 * eye), FullGaussianNoise(0.5 * eye))
    measurement = GaussianMeasurement(1, 1, LinearMap(1, 1, 0.8 * eye), FullGaussianNoise(0.3 * eye))
    prior = GaussianPrior(torch.zeros(1, dtype=F64), eye)
    resampler = Resampler("multinomial", ess_threshold=1.0, record_ancestor_log_prob=True)
    pf = build_filter(
        dynamics=dynamics, measurement=measurement, prior=prior, num_particles=N, resampler=resampler
    )
    return pf.double(), resampler


def _window():
    return TensorDict({"observation": OBSERVATION}, [1, L])


def _replay(assignment):
    steps = iter(assignment)
    return lambda log_weight: torch.tensor([next(steps)], dtype=torch.long)


def _exact_expectations(pf, resampler, params):
    """Enumerate every ancestor assignment of steps 0..L-2 and return ``(gradient of
    sum_a p(a) log Z(a), sum_a p(a) grad log Z(a))``: the exact gradient of the expected
    ELBO, and the exact mean of the paper's (values-only) estimator."""
    expected = values_mean = torch.zeros((), dtype=F64)
    per_step = list(itertools.product(range(N), repeat=N))
    total_probability = 0.0
    for assignment in itertools.product(per_step, repeat=L - 1):
        resampler.scheme = _replay([*assignment, (0,) * N])  # the last step's ancestors: any
        torch.manual_seed(NOISE_SEED)
        outputs, _ = pf.filter(_window())
        probability = outputs.get(ANCESTOR_LOG_PROB_KEY)[0, : L - 1].sum().exp()
        log_evidence = outputs.get("log_evidence")[0].sum()
        expected = expected + probability * log_evidence
        values_mean = values_mean + probability.detach() * log_evidence
        total_probability += probability.item()
    assert total_probability == pytest.approx(1.0, abs=1e-12)
    exact = torch.autograd.grad(expected, params, retain_graph=True)
    paper = torch.autograd.grad(values_mean, params)
    return _flat(exact), _flat(paper)


def _flat(grads) -> torch.Tensor:
    return torch.cat([g.reshape(-1) for g in grads])


def _estimator_gradients(pf, resampler, params, resampling_gradient, draws):
    generator = torch.Generator().manual_seed(0)

    def multinomial(log_weight):
        probs = torch.softmax(log_weight.detach(), -1)
        return torch.multinomial(probs, N, replacement=True, generator=generator)

    resampler.scheme = multinomial
    loss_module = OnlineELBOLoss(pf, resampling_gradient=resampling_gradient)
    grads = []
    for _ in range(draws):
        torch.manual_seed(NOISE_SEED)
        loss = loss_module(_window())["loss_elbo"]
        grads.append(-_flat(torch.autograd.grad(loss, params)))
    return torch.stack(grads)


def test_score_gradient_is_unbiased_and_values_gradient_is_not():
    pf, resampler = _filter()
    params = [p for p in pf.parameters() if p.requires_grad]
    assert len(params) == 2  # the dynamics' and the measurement's gain
    exact, paper = _exact_expectations(pf, resampler, params)
    # The paper's estimator misses the ancestors' dependence on the weights (exact figures).
    assert (paper - exact).abs().max() > 0.1
    draws = 1000
    for gradient, reference in (("score", exact), ("values", paper)):
        grads = _estimator_gradients(pf, resampler, params, gradient, draws)
        standard_error = grads.std(0) / math.sqrt(draws)
        # the Monte Carlo mean of each estimator is within 4 standard errors of its exact mean
        assert torch.all((grads.mean(0) - reference).abs() < 4 * standard_error), gradient
        print(gradient, grads.mean(0).tolist(), standard_error.tolist(), exact.tolist(), paper.tolist())


def test_score_term_value_is_zero_and_loss_unchanged():
    pf, _ = _filter()
    torch.manual_seed(3)
    plain = OnlineELBOLoss(pf)(_window())["loss_elbo"]
    torch.manual_seed(3)
    scored = OnlineELBOLoss(pf, resampling_gradient="score")(_window())["loss_elbo"]
    assert scored.item() == plain.item()


def test_leave_one_out_baseline_uses_the_other_streams_of_the_same_member():
    evidence = torch.tensor([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0], [0.0, 1.0]])
    log_prob = torch.zeros(4, 2, requires_grad=True)
    term = score_function_term(evidence, log_prob, members=2, baseline="leave_one_out")
    grad = torch.autograd.grad(term.sum(), log_prob)[0]
    # rewards at t=0 are the t=1 increments: member 0 rows (2, 4), member 1 rows (6, 1)
    assert grad[:, 0].tolist() == [2.0 - 4.0, 4.0 - 2.0, 6.0 - 1.0, 1.0 - 6.0]
    assert grad[:, 1].tolist() == [0.0] * 4


def test_score_errors_name_what_is_missing():
    pf, _ = _filter()
    pf.step.module["resample"].record_ancestor_log_prob = False
    with pytest.raises(ValueError, match="record_ancestor_log_prob=True"):
        OnlineELBOLoss(pf, resampling_gradient="score")(_window())
    with pytest.raises(ValueError, match="independent ancestor draws"):
        Resampler("systematic", record_ancestor_log_prob=True)
    with pytest.raises(ValueError, match="resampling_gradient"):
        OnlineELBOLoss(pf, resampling_gradient="reinforce")
    with pytest.raises(ValueError, match="score_baseline"):
        OnlineELBOLoss(pf, score_baseline="mean")
    with pytest.raises(ValueError, match="2 streams per ensemble member"):
        score_function_term(torch.zeros(1, 3), torch.zeros(1, 3), baseline="leave_one_out")
    with pytest.raises(ValueError, match="expected shape"):
        score_function_term(torch.zeros(1, 3), torch.zeros(1, 2))


def test_resampler_records_the_drawn_ancestors_log_probability():
    torch.manual_seed(0)
    log_weight = torch.log_softmax(torch.randn(3, 6, dtype=F64), -1)
    identity = torch.arange(6, dtype=F64).expand(3, 6).unsqueeze(-1)
    td = TensorDict({"candidates": TensorDict({"x": identity, "log_weight": log_weight}, [3, 6])}, [3])
    out = Resampler("multinomial", ess_threshold=1.0, record_ancestor_log_prob=True)(td)
    ancestors = out["particles", "x"].squeeze(-1).long()
    expected = log_weight.gather(-1, ancestors).sum(-1)
    torch.testing.assert_close(out[ANCESTOR_LOG_PROB_KEY], expected)


def test_rows_not_resampled_record_zero():
    torch.manual_seed(0)
    log_weight = torch.log_softmax(torch.tensor([[0.0, 0.0, 0.0, 0.0], [3.0, 0.0, 1.0, 0.0]]), -1)
    identity = torch.arange(4.0).expand(2, 4).unsqueeze(-1)
    td = TensorDict({"candidates": TensorDict({"x": identity, "log_weight": log_weight}, [2, 4])}, [2])
    out = Resampler("multinomial", ess_threshold=0.5, record_ancestor_log_prob=True)(td)
    assert out["resampled"].tolist() == [False, True]
    ancestors = out["particles", "x"].squeeze(-1).long()
    assert ancestors[0].tolist() == [0, 1, 2, 3]
    assert out[ANCESTOR_LOG_PROB_KEY][0].item() == 0.0
    expected = log_weight[1].gather(-1, ancestors[1]).sum()
    assert out[ANCESTOR_LOG_PROB_KEY][1].item() == pytest.approx(expected.item())
