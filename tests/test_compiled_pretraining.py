"""Pre-training with ``compile_step=True``: the likelihood objective's densities compiled.

``torch.compile`` fuses the densities' arithmetic into generated kernels that round
differently, and the likelihood objective draws no random number: so the loss and every
gradient of a compiled pass must equal the eager ones to float32 tolerance (a few ulp of each
quantity's scale, summed over the rows), and a short pre-training must follow the eager one
step for step within the same tolerance compounded over its steps. The first call compiles
(about half a minute on a 2-core CPU).
"""

from __future__ import annotations

import torch
from test_compiled_step import D, _filter, needs_compiler

from oldpf_td.data.lgssm import lgssm_params, simulate_lgssm
from oldpf_td.experiments.tasks.tracking.models import TrackingDynamics
from oldpf_td.experiments.tasks.tracking.simulator import initial_state, tracking_params
from oldpf_td.objectives import ComponentLikelihoodLoss, likelihood
from oldpf_td.objectives.likelihood import component_log_density, filter_components, has_density
from oldpf_td.offline import pretrain
from oldpf_td.optim import make_optimizer


def _trajectories(count: int = 6):
    return simulate_lgssm(lgssm_params(D), count, 9, generator=torch.Generator().manual_seed(2))


@needs_compiler
def test_compiled_likelihood_equals_eager_with_its_gradients():
    pf, data = _filter(), _trajectories()
    results = []
    for compiled in (False, True):
        loss = ComponentLikelihoodLoss(pf, compiled=compiled)(data)["loss_likelihood"]
        results.append((loss, torch.autograd.grad(loss, list(pf.parameters()))))
    (eager, eager_grads), (loss, grads) = results
    torch.testing.assert_close(loss, eager, rtol=0, atol=1e-5 * max(eager.abs().item(), 1.0))
    for grad, reference in zip(grads, eager_grads, strict=True):
        scale = max(reference.abs().max().item(), 1e-3)
        torch.testing.assert_close(grad, reference, rtol=0, atol=1e-5 * scale)


@needs_compiler
def test_a_compiled_filter_pretrains_as_the_eager_one():
    """``compile_step=True`` compiles the likelihood objective's densities: three steps of
    pre-training from one start give the eager losses."""
    losses = []
    for compiled in (False, True):
        pf = _filter()
        pf.compile_step = compiled
        optimizer = make_optimizer(pf.parameters(), lr=0.01)
        losses.append(
            pretrain(pf, _trajectories(), optimizer, batch_size=2, objective="likelihood", epochs=1)
        )
    eager, compiled = torch.tensor(losses[0]), torch.tensor(losses[1])
    assert len(eager) == 3
    torch.testing.assert_close(compiled, eager, rtol=0, atol=1e-4 * eager.abs().max().item())


def test_has_density_tells_the_models_without_one():
    """Tracking dynamics raise ``NotImplementedError`` for their density; a flow has one."""
    params = tracking_params("online")
    x = initial_state(params, 3)[:, None]
    assert has_density(TrackingDynamics(params), x, x) is False
    dynamics = _filter().step.module["propose"].dynamics
    y = torch.zeros(3, 1, D)
    assert has_density(dynamics, y, y) is True


def test_the_densities_trace_as_one_graph():
    """A graph break would run the densities as several graphs with Python between them."""
    pf, data = _filter(), _trajectories()
    state, observation = data["state"], data["observation"]
    x_prev, x = state[:, :-1].reshape(-1, 1, D), state[:, 1:].reshape(-1, 1, D)
    y = observation[:, 1:].reshape(-1, D)
    explained = torch._dynamo.explain(component_log_density)(filter_components(pf), True, x, x_prev, y)
    assert explained.graph_break_count == 0, [str(reason) for reason in explained.break_reasons]
    assert explained.graph_count == 1


def test_a_compiled_filter_pretrains_through_the_compiled_densities(monkeypatch):
    calls = []

    def spy():
        calls.append(1)
        return component_log_density

    monkeypatch.setattr(likelihood, "compiled_log_density", spy)
    pf = _filter()
    pretrain(pf, _trajectories(), make_optimizer(pf.parameters()), batch_size=2, objective="likelihood")
    assert not calls
    pf.compile_step = True
    pretrain(pf, _trajectories(), make_optimizer(pf.parameters()), batch_size=2, objective="likelihood")
    assert len(calls) == 3
