"""The compiled fused step (``compile_step=True``) against the eager fused step.

``torch.compile`` with inductor's ``fallback_random`` draws the same random numbers as the eager
step (eager torch's kernels, the default generator, the same order), and fuses the arithmetic
into generated kernels that round differently: so from one seed the per-step outputs, the final
particles and the gradients must equal the eager ones to float32 tolerance (a few ulp of each
quantity's scale, compounded over the window's steps), and the resampling flags exactly. The
model is a small NF-DPF (every parameter moved off the identity start, so that the flows act)
over a short window, where no resampling draw lands within rounding of a boundary between two
particles (the same ancestors: checked through the final particles). The first call compiles
(about a minute on a 2-core CPU).
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf
from tensordict import TensorDict

from oldpf_td.data.lgssm import lgssm_params, simulate_lgssm
from oldpf_td.experiments.filters_from_config import make_filter
from oldpf_td.experiments.registry import make_data
from oldpf_td.modules import fused_step as fused_module
from oldpf_td.modules.filter import STEP_OUTPUT_KEYS, build_filter
from oldpf_td.modules.fused_step import FusedStep, fuse
from oldpf_td.modules.linear_gaussian import known_linear_gaussian
from oldpf_td.modules.nfdpf import nf_dpf
from oldpf_td.modules.priors import GaussianPrior

D, B, L, N = 2, 3, 6, 16

needs_compiler = pytest.mark.skipif(
    shutil.which("c++") is None and shutil.which("g++") is None,
    reason="torch.compile's CPU backend needs a C++ compiler",
)


def _filter(resampler: str = "multinomial", ess_threshold: float = 1.0) -> torch.nn.Module:
    params = lgssm_params(D)
    prior = GaussianPrior(params.initial_mean, params.initial_cov)
    torch.manual_seed(0)
    pf = nf_dpf(
        D,
        D,
        prior,
        num_particles=N,
        hidden=(8,),
        num_blocks=2,
        resampler=resampler,
        ess_threshold=ess_threshold,
    )
    generator = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for parameter in pf.parameters():
            parameter.add_(0.05 * torch.randn(parameter.shape, generator=generator))
    return pf


def _window(missing: bool = False) -> TensorDict:
    y = simulate_lgssm(lgssm_params(D), B, L, generator=torch.Generator().manual_seed(2))["observation"]
    if missing:
        y[0, 1] = float("nan")
        y[:, 3] = float("nan")
    return TensorDict({"observation": y}, batch_size=[B, L])


def _run(pf, window: TensorDict, compiled: bool):
    pf.compile_step = compiled
    outputs, particles = pf.filter(window, generator=torch.Generator().manual_seed(3))
    grads = torch.autograd.grad(outputs["log_evidence"].sum(), list(pf.parameters()))
    return outputs, particles, grads


def _forward_both(pf, window: TensorDict, **call):
    """``(eager, compiled)``: the filter's ``(outputs, particles)`` over ``window`` without gradient
    under each choice, from one seed (``call``: more arguments of the call)."""
    results = []
    for compiled in (False, True):
        pf.compile_step = compiled
        with torch.no_grad():
            results.append(pf.filter(window, generator=torch.Generator().manual_seed(3), **call))
    return results


@pytest.fixture
def call_lengths(monkeypatch) -> list[int]:
    """The number of steps of each compiled call (through the real compiled function)."""
    lengths: list[int] = []
    compiled = fused_module.compiled_steps()

    def counted(step, x, log_weight, ys, observed):
        lengths.append(ys.shape[1])
        return compiled(step, x, log_weight, ys, observed)

    monkeypatch.setattr(fused_module, "compiled_steps", lambda: counted)
    return lengths


def _assert_same_filter(outputs, particles, eager_outputs, eager_particles) -> None:
    """The flags equal, the values within 1e-5 of each quantity's scale (at least 1)."""
    for key in ("resampled", "degenerate"):
        assert torch.equal(outputs[key], eager_outputs[key]), key
    for key in ("log_evidence", "estimate", "ess"):
        scale = eager_outputs[key].abs().max().item()
        torch.testing.assert_close(outputs[key], eager_outputs[key], rtol=0, atol=1e-5 * max(scale, 1.0))
    torch.testing.assert_close(particles["x"], eager_particles["x"], rtol=0, atol=1e-5)
    torch.testing.assert_close(particles["log_weight"], eager_particles["log_weight"], rtol=0, atol=1e-6)


@needs_compiler
def test_compiled_step_equals_eager_to_float_tolerance():
    pf, window = _filter(), _window()
    eager_outputs, eager_particles, eager_grads = _run(pf, window, compiled=False)
    outputs, particles, grads = _run(pf, window, compiled=True)
    assert set(outputs.keys()) == set(eager_outputs.keys())
    _assert_same_filter(outputs, particles, eager_outputs, eager_particles)
    for grad, eager in zip(grads, eager_grads, strict=True):
        torch.testing.assert_close(grad, eager, rtol=0, atol=1e-4 * max(eager.abs().max().item(), 1e-3))


@needs_compiler
def test_compiled_step_with_missing_rows_and_adaptive_resampling():
    """Forward only: missing observation rows (the mask enters the compiled step) and systematic
    resampling where the ESS falls below half (the resampled flags must agree exactly)."""
    pf = _filter("systematic", ess_threshold=0.5)
    (eager_outputs, eager_particles), (outputs, particles) = _forward_both(pf, _window(missing=True))
    assert not eager_outputs["resampled"].all() and eager_outputs["resampled"].any()
    _assert_same_filter(outputs, particles, eager_outputs, eager_particles)


def test_compile_step_refuses_a_step_that_cannot_run_fused():
    pf, window = _filter(), _window()
    pf.compile_step, pf.fused = True, False
    with pytest.raises(ValueError, match="compile_step=True compiles the fused step, and fused is False"):
        pf.filter(window)
    pf.fused = None
    handle = pf.step.register_forward_hook(lambda module, args, out: None)
    with pytest.raises(ValueError, match=r"compile_step=True: the step cannot run fused: .*hooks"):
        pf.filter(window)
    handle.remove()


def test_the_filter_config_switches_the_compiled_step():
    config = OmegaConf.load(Path(__file__).parents[1] / "configs" / "filter" / "nf.yaml")
    experiment = OmegaConf.create({"name": "lgssm", "d": D, "variant": "code"})
    data = make_data(experiment, [0], 2, 4, 5)
    assert make_filter(data, config, N).compile_step is False
    config.compile_step = True
    assert make_filter(data, config, N).compile_step is True


def _bootstrap_lgssm() -> torch.nn.Module:
    dynamics, measurement, prior = known_linear_gaussian(lgssm_params(D))
    return build_filter(
        dynamics=dynamics, measurement=measurement, prior=prior, num_particles=N, resampler="multinomial"
    )


@pytest.mark.parametrize("make", [_filter, _bootstrap_lgssm], ids=["nf_dpf", "bootstrap_lgssm"])
def test_the_compiled_step_is_one_graph(make):
    """A graph break would run the step as several graphs with Python between them (slower than
    eager at few streams): three fused steps of both filters must trace as one graph, also after
    eager windows (which fill the modules' caches)."""
    pf = make()
    with torch.no_grad():
        pf.filter(_window())
    fused = fuse(pf.step, pf.observation_key, pf.outputs, STEP_OUTPUT_KEYS, None)
    particles = pf.init_particles(B)
    ys = _window()["observation"][:, :3]
    with torch.no_grad():
        explained = torch._dynamo.explain(FusedStep.advance_steps)(
            fused, particles["x"], particles["log_weight"], ys, None
        )
    assert explained.graph_break_count == 0, [str(reason) for reason in explained.break_reasons]
    assert explained.graph_count == 1


@needs_compiler
def test_compiled_bootstrap_lgssm_equals_eager():
    """The linear Gaussian bootstrap filter: its likelihood's inverse factor is solved inside the
    graph (``FullGaussianNoise``'s cache is eager-only), the same values."""
    (eager_outputs, eager_particles), (outputs, particles) = _forward_both(_bootstrap_lgssm(), _window())
    _assert_same_filter(outputs, particles, eager_outputs, eager_particles)


@needs_compiler
def test_unrolled_compiled_calls_equal_eager(call_lengths):
    """Four steps a compiled call over a six-step window (a call of four, then one of the last
    two), with missing rows: the same draws in the same order, the same values as eager."""
    pf = _bootstrap_lgssm()
    pf.compile_unroll = 4
    (eager_outputs, eager_particles), (outputs, particles) = _forward_both(pf, _window(missing=True))
    assert call_lengths == [4, 2]
    _assert_same_filter(outputs, particles, eager_outputs, eager_particles)


@needs_compiler
def test_unrolled_compiled_calls_keep_every_step_s_cloud_in_the_tensordict_form(call_lengths):
    """``pf(window)`` keeps each step's cloud, so its compiled calls run a step each (as with
    labels): every cloud equal to the eager filter's to float tolerance, step by step."""
    pf = _bootstrap_lgssm()
    pf.compile_unroll = 4
    clouds = []
    for compiled in (False, True):
        pf.compile_step = compiled
        with torch.no_grad():
            clouds.append(pf(_window(), generator=torch.Generator().manual_seed(3))["next", "particles"])
    assert call_lengths == [1] * L
    torch.testing.assert_close(clouds[1]["x"], clouds[0]["x"], rtol=0, atol=1e-5)
    torch.testing.assert_close(clouds[1]["log_weight"], clouds[0]["log_weight"], rtol=0, atol=1e-6)
    assert not torch.equal(clouds[0]["x"][:, 1], clouds[0]["x"][:, 2])  # a cloud a step


@needs_compiler
def test_unrolled_compiled_calls_condition_on_labels_after_each_step(call_lengths):
    """With labels the compiled calls run a step each, so the cloud is conditioned after every
    labelled step, as in the eager filter."""
    pf = _bootstrap_lgssm()
    pf.compile_unroll = 4
    labels = simulate_lgssm(lgssm_params(D), B, L, generator=torch.Generator().manual_seed(2))["state"]
    labels[:, ::2] = float("nan")
    (eager_outputs, eager_particles), (outputs, particles) = _forward_both(pf, _window(), labels=labels)
    assert call_lengths == [1] * L
    assert torch.equal(eager_particles["x"][0, 0], labels[0, -1])
    _assert_same_filter(outputs, particles, eager_outputs, eager_particles)


def test_compile_unroll_must_be_a_positive_integer():
    with pytest.raises(ValueError, match="compile_unroll must be an integer >= 1, got 0"):
        dynamics, measurement, prior = known_linear_gaussian(lgssm_params(D))
        build_filter(
            dynamics=dynamics, measurement=measurement, prior=prior, num_particles=N, compile_unroll=0
        )
    pf = _bootstrap_lgssm()
    with pytest.raises(ValueError, match=r"compile_unroll must be an integer >= 1, got 2\.5"):
        pf.compile_unroll = 2.5


@pytest.mark.parametrize("outside", [8, fused_module.RECOMPILE_LIMIT, 1000])
def test_the_recompile_limit_is_raised_never_lowered(outside: int) -> None:
    """Inside the block dynamo keeps at least ``RECOMPILE_LIMIT`` graphs a function (its default 8
    sent a case eagerly); a higher limit set by the user stays, and the old one comes back."""
    import torch._dynamo

    with torch._dynamo.config.patch(recompile_limit=outside):
        with fused_module.recompile_limit():
            assert torch._dynamo.config.recompile_limit == max(outside, fused_module.RECOMPILE_LIMIT)
        assert torch._dynamo.config.recompile_limit == outside


@needs_compiler
@pytest.mark.parametrize("streams", [1, B])
def test_compiled_adaptive_resampling_inverts_the_cdf_only_in_steps_with_a_due_row(streams, monkeypatch):
    """ESS-adaptive resampling compiled: the inversion of the CDF is a ``torch.cond`` branch
    of the one graph, taken in the steps where some row is due; outputs, particles and
    gradients equal to the bit those of the compiled step inverting it in every step (one
    stream: steps that resample and steps that do not; three: rows that do and rows that do not)."""
    from oldpf_td.modules import resampling

    pf = _filter("systematic", ess_threshold=0.1)
    window = _window()[:streams]
    fused = fuse(pf.step, pf.observation_key, pf.outputs, STEP_OUTPUT_KEYS, None)
    particles = pf.init_particles(streams)
    with torch.no_grad():
        explained = torch._dynamo.explain(FusedStep.advance_steps)(
            fused, particles["x"], particles["log_weight"], window["observation"][:, :3], None
        )
    assert explained.graph_break_count == 0 and explained.graph_count == 1
    assert "torch.ops.higher_order.cond" in explained.graphs[0].code
    torch._dynamo.reset()
    results = [_run(pf, window, compiled=True)]
    resampled = results[0][0]["resampled"]
    assert not resampled.all() and resampled.any() and (streams > 1 or not resampled.any(0).all())

    def every_step(log_weight, points, due, weight):
        return resampling._invert_all(log_weight.detach(), points.detach(), weight.detach())

    monkeypatch.setattr(resampling, "_inverted_if_any_due", every_step)
    torch._dynamo.reset()
    results.append(_run(pf, window, compiled=True))
    (outputs, state, grads), (every_outputs, every_state, every_grads) = results
    for key in outputs.keys():
        assert torch.equal(outputs[key], every_outputs[key]), key
    for key in ("x", "log_weight"):
        assert torch.equal(state[key], every_state[key]), key
    assert all(torch.equal(a, b) for a, b in zip(grads, every_grads, strict=True))
