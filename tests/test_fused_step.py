"""The fused filter step (oldpf_td.modules.fused_step) against the generic TensorDictSequential step.

One filter runs each window twice from the same generator state, once with ``fused=True`` (which
raises where the step cannot run fused) and once with ``fused=False``: outputs and particle
states must be equal to the bit (``torch.equal``, same keys, shapes, dtypes and devices), and the
gradients of every output with respect to the parameters equal at float tolerance. Steps the
fused path does not know must run the generic step.
"""

from __future__ import annotations

from collections.abc import Callable

import pytest
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictSequential, set_skip_existing

from oldpf_td.data.lgssm import lgssm_params, simulate_lgssm
from oldpf_td.modules import components as c
from oldpf_td.modules.defensive import IndependentGaussian, defend
from oldpf_td.modules.filter import GenericStepWarning, ParticleFilter, build_filter
from oldpf_td.modules.gradients import resampling_gradient_mode
from oldpf_td.modules.linear_gaussian import known_linear_gaussian
from oldpf_td.modules.nfdpf import nf_dpf
from oldpf_td.modules.priors import GaussianPrior
from oldpf_td.modules.resampling import Resampler

D, B, L, N = 3, 4, 9, 16


def _observations(missing: bool = False) -> torch.Tensor:
    y = simulate_lgssm(lgssm_params(D), B, L, generator=torch.Generator().manual_seed(0))["observation"]
    if missing:
        y = y.clone()
        y[1, 2] = float("nan")
        y[2, 4:7] = float("nan")
        y[:, 8] = float("nan")
    return y


def _lgssm_filter(resampler: Resampler | str = "multinomial", **kwargs) -> ParticleFilter:
    dynamics, measurement, prior = known_linear_gaussian(lgssm_params(D))
    for module in (dynamics, measurement):
        module.mean_map.layer.weight.requires_grad_(True)
    return build_filter(
        dynamics=dynamics,
        measurement=measurement,
        prior=prior,
        num_particles=N,
        resampler=resampler,
        **kwargs,
    )


def _defensive_filter(**kwargs) -> ParticleFilter:
    dynamics, measurement, prior = known_linear_gaussian(lgssm_params(D))
    dynamics.mean_map.layer.weight.requires_grad_(True)
    broad = IndependentGaussian(torch.zeros(D), torch.full((D,), 5.0))
    robust, proposal = defend(dynamics, None, broad, broad)
    return build_filter(
        dynamics=robust, proposal=proposal, measurement=measurement, prior=prior, num_particles=N, **kwargs
    )


def _nf_dpf(**kwargs) -> ParticleFilter:
    torch.manual_seed(0)
    prior = GaussianPrior(torch.zeros(D), torch.eye(D))
    return nf_dpf(D, D, prior, num_particles=N, hidden=(8,), **kwargs)


FILTERS: dict[str, Callable[[], ParticleFilter]] = {
    "multinomial": _lgssm_filter,
    "systematic": lambda: _lgssm_filter("systematic"),
    "stratified": lambda: _lgssm_filter("stratified"),
    "residual": lambda: _lgssm_filter("residual"),
    "ess_adaptive": lambda: _lgssm_filter(Resampler("systematic", ess_threshold=0.6)),
    "never": lambda: _lgssm_filter(
        Resampler("multinomial", ess_threshold=0.0, record_ancestor_log_prob=True)
    ),
    "soft": lambda: _lgssm_filter(Resampler("multinomial", soft_alpha=0.5, ess_threshold=0.7)),
    "ancestors": lambda: _lgssm_filter(Resampler("multinomial", record_ancestor_log_prob=True)),
    "log_evidence_only": lambda: _lgssm_filter(outputs=["log_evidence"]),
    "subset": lambda: _lgssm_filter(
        Resampler("multinomial", record_ancestor_log_prob=True), outputs=["ancestor_log_prob", "ess"]
    ),
    "defensive": _defensive_filter,
    "nf_dpf_proposal": _nf_dpf,
    "nf_dpf_bootstrap": lambda: _nf_dpf(bootstrap=True, resampler=Resampler("stratified", ess_threshold=0.5)),
}


def _run(
    pf: ParticleFilter,
    fused: bool,
    y: torch.Tensor,
    particles: TensorDictBase | None,
    seed: int,
    grad: bool,
    labels: torch.Tensor | None = None,
) -> tuple[TensorDict, TensorDictBase, list[torch.Tensor | None]]:
    pf.fused = fused
    parameters = [p for p in pf.parameters() if p.requires_grad]
    with torch.set_grad_enabled(grad):
        outputs, state = pf.filter(
            TensorDict({"observation": y}, [B, L]),
            particles,
            generator=torch.Generator().manual_seed(seed),
            labels=labels,
        )
    grads: list[torch.Tensor | None] = []
    if grad:
        total = sum(v.float().sum() for v in outputs.values() if v.is_floating_point()) + state["x"].sum()
        grads = list(torch.autograd.grad(total, parameters, allow_unused=True))
    return outputs, state, grads


def _assert_same(one: TensorDictBase, other: TensorDictBase) -> None:
    assert type(one) is type(other)
    assert list(one.keys()) == list(other.keys())
    assert one.batch_size == other.batch_size and one.device == other.device
    for key in one.keys():
        a, b = one.get(key), other.get(key)
        assert a.dtype == b.dtype and a.shape == b.shape, key
        assert torch.equal(a, b), key


def _assert_equivalent(
    pf: ParticleFilter, y: torch.Tensor, grad: bool, windows: int = 2, labels: torch.Tensor | None = None
) -> None:
    """Two consecutive windows (the second from the first's detached particles), fused and generic."""
    carried: dict[bool, TensorDictBase | None] = {True: None, False: None}
    for window in range(windows):
        results = {
            fused: _run(pf, fused, y, carried[fused], seed=10 + window, grad=grad, labels=labels)
            for fused in (True, False)
        }
        (fused_out, fused_state, fused_grads), (generic_out, generic_state, generic_grads) = (
            results[True],
            results[False],
        )
        _assert_same(fused_out, generic_out)
        _assert_same(fused_state, generic_state)
        assert len(fused_grads) == len(generic_grads)
        for a, b in zip(fused_grads, generic_grads):
            assert (a is None) == (b is None)
            if a is not None:
                torch.testing.assert_close(a, b)
        carried = {fused: results[fused][1].detach() for fused in (True, False)}


@pytest.mark.parametrize("grad", [False, True], ids=["no_grad", "grad"])
@pytest.mark.parametrize("name", list(FILTERS))
def test_fused_equals_generic(name: str, grad: bool) -> None:
    _assert_equivalent(FILTERS[name](), _observations(), grad)


@pytest.mark.parametrize("name", ["multinomial", "ess_adaptive", "defensive", "nf_dpf_proposal"])
def test_fused_equals_generic_with_missing_observations(name: str) -> None:
    _assert_equivalent(FILTERS[name](), _observations(missing=True), grad=True)


@pytest.mark.parametrize("name", ["multinomial", "soft", "ancestors", "defensive", "nf_dpf_proposal"])
def test_fused_equals_generic_stop_gradient(name: str) -> None:
    with resampling_gradient_mode("stop_gradient"):
        _assert_equivalent(FILTERS[name](), _observations(missing=True), grad=True)


@pytest.mark.parametrize("name", ["multinomial", "defensive", "nf_dpf_proposal"])
def test_fused_equals_generic_with_labels(name: str) -> None:
    """The cloud conditioned on exact labels at a few steps (some streams only), both paths."""
    pf, y = FILTERS[name](), _observations()
    labels = torch.full((B, L, pf.state_dim), float("nan"))
    labels[0, 1] = 0.5
    labels[:, L - 1] = -0.25
    _assert_equivalent(pf, y, grad=True, labels=labels)


def test_default_generator_draws_the_same() -> None:
    pf, y = _lgssm_filter(), _observations()
    runs = []
    for fused in (True, False):
        pf.fused = fused
        torch.manual_seed(5)
        runs.append(pf.filter(TensorDict({"observation": y}, [B, L])))
        runs[-1] = (*runs[-1], torch.rand(1))  # the default generator advanced alike
    _assert_same(runs[0][0], runs[1][0])
    _assert_same(runs[0][1], runs[1][1])
    assert torch.equal(runs[0][2], runs[1][2])


def test_automatic_choice_fuses_build_filter() -> None:
    pf = _lgssm_filter()
    assert pf.fused is None
    assert pf._fused_step(None) is not None
    pf.fused = False
    assert pf._fused_step(None) is None


def _falls_back(
    pf: ParticleFilter, y: torch.Tensor, match: str, particles: TensorDictBase | None = None
) -> None:
    """``fused=True`` raises, and the automatic choice runs the generic step."""
    window = TensorDict({"observation": y}, [B, L])
    pf.fused = True
    with pytest.raises(ValueError, match=match):
        pf.filter(window, particles)
    pf.fused = None
    assert pf._fused_step(particles) is None


def _readme_filter(container: type[TensorDictSequential] = TensorDictSequential) -> ParticleFilter:
    """The README's composition: the library's modules in a sequential of ``container``."""
    dynamics, measurement, prior = known_linear_gaussian(lgssm_params(D))
    dynamics.mean_map.layer.weight.requires_grad_(True)
    step = container(
        c.Propose(None, dynamics), c.Likelihood(measurement), c.Weigh(True), c.Estimate(), Resampler()
    )
    return ParticleFilter(step, prior, N)


@pytest.mark.parametrize("grad", [False, True], ids=["no_grad", "grad"])
def test_a_plain_sequential_of_library_modules_runs_fused(grad: bool) -> None:
    pf = _readme_filter()
    assert pf._fused_step(None) is not None
    _assert_equivalent(pf, _observations(missing=True), grad)


def test_a_sequential_subclass_runs_generic() -> None:
    class Logged(TensorDictSequential):
        pass

    _falls_back(_readme_filter(Logged), _observations(), "not a TensorDictSequential or a FilterStep")


def test_the_generic_step_is_warned_about_once_per_filter_and_reason() -> None:
    pf, window = _lgssm_filter(), TensorDict({"observation": _observations()}, [B, L])
    pf.step.module["weigh"].register_forward_pre_hook(lambda module, args: None)
    with pytest.warns(GenericStepWarning, match="has hooks") as caught:
        pf.filter(window)
        pf.filter(window)
    assert len([w for w in caught if issubclass(w.category, GenericStepWarning)]) == 1
    other = _lgssm_filter()
    other.step.module["weigh"].register_forward_pre_hook(lambda module, args: None)
    with pytest.warns(GenericStepWarning):  # another filter is told again
        other(window)


@pytest.mark.parametrize("case", ["fused_false", "marginal", "fused"])
def test_no_warning_where_the_generic_step_is_chosen_or_the_step_fuses(case: str) -> None:
    import warnings

    pf, window = _lgssm_filter(), TensorDict({"observation": _observations()}, [B, L])
    pf.fused = False if case == "fused_false" else None
    mode = "marginal" if case == "marginal" else "values"
    with warnings.catch_warnings():
        warnings.simplefilter("error", GenericStepWarning)
        with resampling_gradient_mode(mode):
            pf.filter(window)


def test_unknown_module_runs_generic() -> None:
    class Shout(c.Estimate):
        pass

    pf = _lgssm_filter()
    pf.step.module["estimate"] = Shout()
    _falls_back(pf, _observations(), "composition")


def test_hooks_run_generic() -> None:
    pf, calls = _lgssm_filter(), []
    pf.step.module["weigh"].register_forward_pre_hook(lambda module, args: calls.append(1))
    _falls_back(pf, _observations(), "hooks")
    pf.filter(TensorDict({"observation": _observations()}, [B, L]))
    assert len(calls) == L


def test_marginal_mode_runs_generic() -> None:
    with resampling_gradient_mode("marginal"):
        _falls_back(_lgssm_filter(), _observations(), "marginal")


def test_skip_existing_runs_generic() -> None:
    with set_skip_existing(True):
        _falls_back(_lgssm_filter(), _observations(), "default configuration")


def test_particles_with_other_leaves_run_generic() -> None:
    pf = _lgssm_filter()
    particles = pf.init_particles(B)
    particles.set("age", torch.zeros(B, N))
    _falls_back(pf, _observations(), "exactly the tensors", particles)


def test_outputs_the_step_does_not_write_run_generic() -> None:
    _falls_back(_lgssm_filter(outputs=["ancestor_log_prob"]), _observations(), "does not write")


class _Volatility(torch.nn.Module):
    """A user's own dynamics: plain ``sample`` and ``log_prob``, no library part."""

    state_dim = 1

    def __init__(self) -> None:
        super().__init__()
        self.log_sigma = torch.nn.Parameter(torch.tensor(-1.2))

    def sample(self, x_prev: torch.Tensor) -> torch.Tensor:
        return -1.0 + 0.95 * (x_prev + 1.0) + self.log_sigma.exp() * torch.randn_like(x_prev)

    def log_prob(self, x: torch.Tensor, x_prev: torch.Tensor) -> torch.Tensor:
        z = (x - (-1.0 + 0.95 * (x_prev + 1.0))) / self.log_sigma.exp()
        return (-0.5 * z.square() - self.log_sigma - 0.9189385332046727).squeeze(-1)


class _Returns(torch.nn.Module):
    """A user's own measurement: ``y ~ N(0, exp(x))``."""

    state_dim, obs_dim = 1, 1

    def log_prob(self, y: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        return (-0.5 * (y.unsqueeze(1) ** 2 * torch.exp(-x) + x + 1.8378770664093453)).squeeze(-1)


class _Stationary(torch.nn.Module):
    state_dim = 1

    def sample(self, batch_size: int, num_particles: int) -> torch.Tensor:
        return -1.0 + torch.randn(batch_size, num_particles, 1)


@pytest.mark.parametrize("grad", [False, True], ids=["no_grad", "grad"])
def test_a_users_own_model_runs_fused_over_a_long_window(grad: bool) -> None:
    """A bootstrap filter of a model written to the protocol runs on the fused step; over 150
    steps (the no-gradient record copies its rows 64 steps at a time) fused and generic agree."""
    dynamics = _Volatility()
    pf = build_filter(
        dynamics=dynamics,
        measurement=_Returns(),
        prior=_Stationary(),
        num_particles=N,
        resampler="systematic",
    )
    assert pf._fused_step(None) is not None
    length = 150
    y = torch.randn(B, length, 1, generator=torch.Generator().manual_seed(3))
    results = []
    for fused in (True, False):
        pf.fused = fused
        with torch.set_grad_enabled(grad):
            outputs, state = pf.filter(
                TensorDict({"observation": y}, [B, length]), generator=torch.Generator().manual_seed(4)
            )
        grads = torch.autograd.grad(outputs["log_evidence"].sum(), [dynamics.log_sigma]) if grad else ()
        results.append((outputs, state, grads))
    (fused_out, fused_state, fused_grads), (generic_out, generic_state, generic_grads) = results
    _assert_same(fused_out.detach(), generic_out.detach())
    _assert_same(fused_state.detach(), generic_state.detach())
    assert 0.0 < fused_out["resampled"].float().mean() < 1.0
    for a, b in zip(fused_grads, generic_grads):
        torch.testing.assert_close(a, b)


@pytest.mark.parametrize("grad", [False, True], ids=["no_grad", "grad"])
@pytest.mark.parametrize("outputs", [None, ["log_evidence"]], ids=["all", "log_evidence"])
def test_the_uniform_weights_normaliser_kept_over_a_window_changes_no_bit(grad, outputs, monkeypatch) -> None:
    """Resampling every row to uniform weights, the fused step keeps their normaliser for the
    window's next steps: outputs, particles and gradients equal to the bit those of the fused
    step computing it at every step (``_prev_total`` disabled), over two windows."""
    from oldpf_td.modules.fused_step import FusedStep

    kept_total = FusedStep._prev_total
    used: list[bool] = []

    def counting(self, log_weight):
        total = kept_total(self, log_weight)
        used.append(total is not None)
        return total

    pf = _lgssm_filter(Resampler("multinomial", ess_threshold=1.0), outputs=outputs)
    y = _observations()
    runs = []
    for prev_total in (counting, lambda self, log_weight: None):
        monkeypatch.setattr(FusedStep, "_prev_total", prev_total)
        first = _run(pf, True, y, None, seed=3, grad=grad)
        second = _run(pf, True, y, first[1].detach(), seed=4, grad=grad)
        runs.append((first, second))
    assert used.count(True) == 2 * (L - 1)  # every step of each window but its first
    for (out, state, grads), (out_again, state_again, grads_again) in zip(*runs):
        _assert_same(out, out_again)
        _assert_same(state, state_again)
        assert len(grads) == len(grads_again) and all(
            torch.equal(a, b) for a, b in zip(grads, grads_again) if a is not None
        )
