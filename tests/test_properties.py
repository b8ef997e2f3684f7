"""Property-based tests (hypothesis) of the filters' contracts on valid and invalid inputs.

Valid inputs, drawn over state dims ``d in {1, 2, 3, 5}``, observation dims ``{1, 2, 3}``,
``N in {1, 2, 7, 50}``, ``L in {1, 3, 10}``, ``B in {1, 2, 4}``, float32/float64, every
built-in resampling scheme and ESS thresholds ``{0, 0.5, 1}`` (plus soft resampling and
missing observations), run through a bootstrap filter with a known linear Gaussian model and
through the NF-DPF (``nf_dpf(d, dy, prior)``): outputs have the documented shapes and dtypes,
are finite, and the returned particles' log-weights are normalised.

Invalid inputs raise ``ValueError``/``KeyError`` whose message names the problem; each test
asserts a distinctive part of the message (the expected shape, the offending index, ...).
The input-check gaps these tests found (now fixed) are the tests at the end.

Everything is seeded: hypothesis runs derandomised (no example database) and each example
seeds torch itself. Rerun with::

    .venv/bin/pytest tests/test_properties.py -q -p no:cacheprovider
"""

from __future__ import annotations

import math
import re

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from tensordict import TensorDict

from oldpf_td.data.windows import RollingWindows
from oldpf_td.modules.filter import ParticleFilter, build_filter
from oldpf_td.modules.linear_gaussian import LGSSMParams, known_linear_gaussian
from oldpf_td.modules.nfdpf import nf_dpf
from oldpf_td.modules.priors import GaussianPrior
from oldpf_td.modules.resampling import Resampler, resampler_names
from oldpf_td.online import OnlineLearner
from oldpf_td.optim import make_optimizer

SCHEMES = ("multinomial", "residual", "stratified", "systematic")
STATE_DIMS = (1, 2, 3, 5)
OBS_DIMS = (1, 2, 3)
PARTICLES = (1, 2, 7, 50)
LENGTHS = (1, 3, 10)
BATCHES = (1, 2, 4)
DTYPES = (torch.float32, torch.float64)
THRESHOLDS = (0.0, 0.5, 1.0)

# Derandomised, no example database: the same examples on every run (hypothesis still keeps its
# caches in the git-ignored .hypothesis/).
VALID = settings(
    max_examples=300,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow],
)
INVALID = settings(max_examples=60, deadline=None, derandomize=True, database=None)


def test_the_builtin_schemes_are_registered() -> None:
    assert set(SCHEMES) <= set(resampler_names())


# --- models --------------------------------------------------------------------------------------


def _params(d: int, dy: int, seed: int = 0) -> LGSSMParams:
    """A stable float64 LGSSM: ``A = 0.7 I``, ``Q = 0.5 I``, ``C`` random ``(dy, d) / sqrt(d)``, ``R = I``."""
    gen = torch.Generator().manual_seed(seed)
    f64 = torch.float64
    return LGSSMParams(
        transition=0.7 * torch.eye(d, dtype=f64),
        transition_cov=0.5 * torch.eye(d, dtype=f64),
        emission=torch.randn(dy, d, generator=gen, dtype=f64) / math.sqrt(d),
        emission_cov=torch.eye(dy, dtype=f64),
        initial_mean=torch.zeros(d, dtype=f64),
        initial_cov=torch.eye(d, dtype=f64),
    )


def _bootstrap(
    d: int,
    dy: int,
    n: int,
    dtype: torch.dtype,
    scheme: str = "systematic",
    ess_threshold: float = 1.0,
    soft_alpha: float | None = None,
) -> ParticleFilter:
    dynamics, measurement, prior = known_linear_gaussian(_params(d, dy))
    resampler = Resampler(scheme, ess_threshold=ess_threshold, soft_alpha=soft_alpha)
    pf = build_filter(
        dynamics=dynamics, measurement=measurement, prior=prior, num_particles=n, resampler=resampler
    )
    return pf.to(dtype)  # known_linear_gaussian builds its fixed maps in the default dtype


def _nf(
    d: int, dy: int, n: int, dtype: torch.dtype, scheme: str = "systematic", ess_threshold: float = 1.0
) -> ParticleFilter:
    prior = GaussianPrior(torch.zeros(d), torch.eye(d))
    pf = nf_dpf(
        d,
        dy,
        prior,
        num_particles=n,
        hidden=(8,),
        num_blocks=1,
        resampler=scheme,
        ess_threshold=ess_threshold,
    ).to(dtype)
    # The flows and residual MLPs start at the identity; perturb them so every block acts.
    with torch.no_grad():
        for p in pf.parameters():
            if p.requires_grad:
                p.add_(0.1 * torch.randn_like(p))
    return pf


def _window(observation: torch.Tensor) -> TensorDict:
    return TensorDict({"observation": observation}, batch_size=observation.shape[:2])


def _observations(b: int, length: int, dy: int, dtype: torch.dtype, missing: bool) -> torch.Tensor:
    """Standard normal observations; with ``missing``, every other step of stream 0 is all-NaN."""
    obs = torch.randn(b, length, dy, dtype=torch.float64).to(dtype)
    if missing:
        obs[0, ::2] = math.nan
    return obs


# --- valid inputs --------------------------------------------------------------------------------


def _check_outputs(
    pf: ParticleFilter,
    outputs: TensorDict,
    particles: TensorDict,
    shape: tuple[int, int, int, int, int],
    dtype: torch.dtype,
) -> None:
    b, length, n, d, _ = shape
    assert outputs.batch_size == torch.Size([b, length])
    assert outputs["estimate"].shape == (b, length, d)
    for key in ("ess", "log_evidence"):
        assert outputs[key].shape == (b, length), key
    for key in ("estimate", "ess", "log_evidence"):
        assert outputs[key].dtype == dtype, key
        assert torch.isfinite(outputs[key]).all(), (key, outputs[key])
    for key in ("resampled", "degenerate"):
        assert outputs[key].dtype == torch.bool and outputs[key].shape == (b, length), key
    assert not outputs["degenerate"].any()
    tol = 1e-4 if dtype == torch.float32 else 1e-9
    ess = outputs["ess"]
    assert (ess >= 1 - tol).all() and (ess <= n * (1 + tol)).all(), ess
    assert particles.batch_size == torch.Size([b, n])
    assert particles["x"].shape == (b, n, d) and particles["x"].dtype == dtype
    log_weight = particles["log_weight"]
    assert log_weight.shape == (b, n) and log_weight.dtype == dtype
    assert torch.isfinite(particles["x"]).all() and torch.isfinite(log_weight).all()
    total = torch.logsumexp(log_weight, -1)
    assert torch.allclose(total, torch.zeros_like(total), atol=tol), total


def _check_policy(outputs: TensorDict, particles: TensorDict, ess_threshold: float, soft: bool) -> None:
    resampled = outputs["resampled"]
    if ess_threshold == 0.0:
        assert not resampled.any()
    if ess_threshold == 1.0:
        assert resampled.all()
    if not soft:
        n = particles.batch_size[1]
        last = resampled[:, -1]
        uniform = torch.full_like(particles["log_weight"][last], -math.log(n))
        assert torch.allclose(particles["log_weight"][last], uniform)


#: The filter configurations both valid-input properties draw from.
FILTER_CASES = {
    "d": st.sampled_from(STATE_DIMS),
    "dy": st.sampled_from(OBS_DIMS),
    "n": st.sampled_from(PARTICLES),
    "length": st.sampled_from(LENGTHS),
    "b": st.sampled_from(BATCHES),
    "dtype": st.sampled_from(DTYPES),
    "scheme": st.sampled_from(SCHEMES),
    "ess_threshold": st.sampled_from(THRESHOLDS),
}
RUN_CASES = {"missing": st.booleans(), "seed": st.integers(0, 2**16)}


def _run_two_windows(pf, b, length, n, d, dy, dtype, missing) -> tuple[TensorDict, TensorDict]:
    """Filter a window (missing rows if asked), then a second one from the returned particles;
    check both, and return the first window's outputs and particles."""
    outputs, particles = pf.filter(_window(_observations(b, length, dy, dtype, missing)))
    _check_outputs(pf, outputs, particles, (b, length, n, d, dy), dtype)
    if missing:  # a missing row contributes nothing to the likelihood
        assert (outputs["log_evidence"][0, ::2] == 0).all()
    # the returned particles carry into the next window
    outputs2, particles2 = pf.filter(_window(_observations(b, length, dy, dtype, False)), particles)
    _check_outputs(pf, outputs2, particles2, (b, length, n, d, dy), dtype)
    return outputs, particles


@VALID
@given(**FILTER_CASES, soft_alpha=st.sampled_from((None, 0.5, 1.0)), **RUN_CASES)
def test_bootstrap_filter_on_valid_inputs(
    d, dy, n, length, b, dtype, scheme, ess_threshold, soft_alpha, missing, seed
) -> None:
    torch.manual_seed(seed)
    pf = _bootstrap(d, dy, n, dtype, scheme, ess_threshold, soft_alpha)
    outputs, particles = _run_two_windows(pf, b, length, n, d, dy, dtype, missing)
    _check_policy(outputs, particles, ess_threshold, soft_alpha not in (None, 1.0))


@VALID
@given(**FILTER_CASES, **RUN_CASES)
def test_nf_dpf_on_valid_inputs(d, dy, n, length, b, dtype, scheme, ess_threshold, missing, seed) -> None:
    torch.manual_seed(seed)
    pf = _nf(d, dy, n, dtype, scheme, ess_threshold)
    outputs, particles = _run_two_windows(pf, b, length, n, d, dy, dtype, missing)
    _check_policy(outputs, particles, ess_threshold, soft=False)


@pytest.mark.parametrize("ess_threshold", THRESHOLDS)
@pytest.mark.parametrize("scheme", SCHEMES)
@pytest.mark.parametrize("kind", ["bootstrap", "nf_dpf"])
def test_one_dimensional_state_works_everywhere(kind: str, scheme: str, ess_threshold: float) -> None:
    """d = 1 (and d_y = 1) over every scheme and threshold, both dtypes and N = 1 and 7,
    whatever hypothesis happened to draw."""
    torch.manual_seed(0)
    build = _bootstrap if kind == "bootstrap" else _nf
    for dtype in DTYPES:
        for n in (1, 7):
            pf = build(1, 1, n, dtype, scheme, ess_threshold)
            outputs, particles = pf.filter(_window(_observations(2, 3, 1, dtype, missing=True)))
            _check_outputs(pf, outputs, particles, (2, 3, n, 1, 1), dtype)
            _check_policy(outputs, particles, ess_threshold, soft=False)


def test_single_particle_has_unit_ess_and_zero_log_weight() -> None:
    torch.manual_seed(0)
    pf = _bootstrap(2, 2, 1, torch.float64, ess_threshold=0.0)
    outputs, particles = pf.filter(_window(_observations(3, 4, 2, torch.float64, False)))
    assert torch.equal(outputs["ess"], torch.ones(3, 4, dtype=torch.float64))
    assert torch.equal(particles["log_weight"], torch.zeros(3, 1, dtype=torch.float64))


# --- invalid inputs: each raises and its message names the problem -------------------------------


def _raises(exc, fragment: str):
    """``pytest.raises`` matching ``fragment`` literally (shapes and indices hold brackets)."""
    return pytest.raises(exc, match=re.escape(fragment))


@INVALID
@given(
    d=st.sampled_from(STATE_DIMS),
    dy=st.sampled_from(OBS_DIMS),
    wrong=st.integers(1, 6),
    b=st.sampled_from(BATCHES),
    length=st.sampled_from(LENGTHS),
    kind=st.sampled_from(["bootstrap", "nf_dpf"]),
)
def test_wrong_observation_last_dim(d, dy, wrong, b, length, kind) -> None:
    if wrong == dy:
        wrong = dy + 1
    pf = (_bootstrap if kind == "bootstrap" else _nf)(d, dy, 3, torch.float32)
    with _raises(ValueError, f"'observation': expected shape {(b, length, dy)}, got {(b, length, wrong)}"):
        pf.filter(_window(torch.zeros(b, length, wrong)))


@pytest.mark.parametrize("kind", ["bootstrap", "nf_dpf"])
def test_observation_with_two_dims_or_not_a_tensordict(kind: str) -> None:
    pf = (_bootstrap if kind == "bootstrap" else _nf)(2, 2, 3, torch.float32)
    # batch [B, L] but observations (B, L): the expected shape is named
    with _raises(ValueError, "'observation': expected shape (4, 5, 2), got (4, 5)"):
        pf.filter(TensorDict({"observation": torch.zeros(4, 5)}, [4, 5]))
    # a one-step window without its time dimension: batch [B], observations (B, d_y)
    with _raises(ValueError, "expected a TensorDict with batch size [B, L]"):
        pf.filter(TensorDict({"observation": torch.zeros(4, 2)}, [4]))
    for not_a_tensordict in (torch.zeros(4, 5, 2), {"observation": torch.zeros(4, 5, 2)}):
        with _raises(ValueError, "window: expected a TensorDict with batch size [B, L]"):
            pf.filter(not_a_tensordict)
    with _raises(KeyError, "window: missing key 'observation'"):
        pf.filter(TensorDict({"obs": torch.zeros(4, 5, 2)}, [4, 5]))
    with _raises(ValueError, "window: length L must be >= 1"):
        pf.filter(TensorDict({"observation": torch.zeros(4, 0, 2)}, [4, 0]))


@INVALID
@given(
    b=st.sampled_from(BATCHES),
    n=st.sampled_from(PARTICLES),
    other_b=st.sampled_from(BATCHES),
    other_n=st.sampled_from(PARTICLES),
    kind=st.sampled_from(["bootstrap", "nf_dpf"]),
)
def test_mismatched_particle_batch(b, n, other_b, other_n, kind) -> None:
    if (other_b, other_n) == (b, n):
        other_n = n + 1
    torch.manual_seed(0)
    pf = (_bootstrap if kind == "bootstrap" else _nf)(2, 2, n, torch.float32)
    other = (_bootstrap if kind == "bootstrap" else _nf)(2, 2, other_n, torch.float32)
    with _raises(ValueError, f"particles: expected batch size {[b, n]}, got {[other_b, other_n]}"):
        pf.filter(_window(torch.zeros(b, 3, 2)), other.init_particles(other_b))


def test_particles_with_wrong_state_dim() -> None:
    pf = _bootstrap(2, 2, 5, torch.float32)
    particles = TensorDict({"x": torch.zeros(1, 5, 3), "log_weight": torch.zeros(1, 5)}, [1, 5])
    with _raises(ValueError, "particles 'x': expected last dimension 2, got (1, 5, 3)"):
        pf.filter(_window(torch.zeros(1, 3, 2)), particles)


@INVALID
@given(
    model_dtype=st.sampled_from(DTYPES),
    obs_dtype=st.sampled_from([torch.float16, torch.bfloat16, torch.float32, torch.float64, torch.int64]),
    kind=st.sampled_from(["bootstrap", "nf_dpf"]),
)
def test_wrong_observation_dtype(model_dtype, obs_dtype, kind) -> None:
    if obs_dtype == model_dtype:
        obs_dtype = torch.int32
    pf = (_bootstrap if kind == "bootstrap" else _nf)(2, 2, 3, model_dtype)
    with _raises(ValueError, f"'observation': expected dtype {model_dtype} on cpu, got {obs_dtype} on cpu"):
        pf.filter(_window(torch.zeros(2, 3, 2, dtype=obs_dtype)))


@INVALID
@given(
    n=st.one_of(
        st.integers(max_value=0),
        st.floats(allow_nan=True),
        st.booleans(),
        st.text(max_size=3),
        st.none(),
    )
)
def test_invalid_num_particles(n) -> None:
    dynamics, measurement, prior = known_linear_gaussian(_params(2, 2))
    message = f"num_particles must be an integer >= 1, got {n!r}"
    with _raises(ValueError, message):
        build_filter(dynamics=dynamics, measurement=measurement, prior=prior, num_particles=n)
    with _raises(ValueError, message):
        nf_dpf(2, 2, prior, num_particles=n)


@INVALID
@given(
    b=st.sampled_from(BATCHES),
    length=st.sampled_from(LENGTHS),
    dy=st.sampled_from(OBS_DIMS),
    where=st.tuples(st.integers(0, 3), st.integers(0, 9), st.integers(0, 2)),
    sign=st.sampled_from([1.0, -1.0]),
    kind=st.sampled_from(["bootstrap", "nf_dpf"]),
)
def test_infinite_observation_is_located(b, length, dy, where, sign, kind) -> None:
    i, t, k = where[0] % b, where[1] % length, where[2] % dy
    obs = torch.zeros(b, length, dy)
    obs[i, t, k] = sign * math.inf
    pf = (_bootstrap if kind == "bootstrap" else _nf)(2, dy, 3, torch.float32)
    with _raises(ValueError, f"'observation': infinite value at (b, t, k) = {(i, t, k)}"):
        pf.filter(_window(obs))


@INVALID
@given(
    b=st.sampled_from(BATCHES),
    length=st.sampled_from(LENGTHS),
    dy=st.sampled_from((2, 3)),
    where=st.tuples(st.integers(0, 3), st.integers(0, 9)),
    nan_components=st.integers(1, 2),
    kind=st.sampled_from(["bootstrap", "nf_dpf"]),
)
def test_partly_nan_observation_is_located(b, length, dy, where, nan_components, kind) -> None:
    i, t = where[0] % b, where[1] % length
    obs = torch.zeros(b, length, dy)
    obs[i, t, : min(nan_components, dy - 1)] = math.nan  # at least one component stays finite
    pf = (_bootstrap if kind == "bootstrap" else _nf)(2, dy, 3, torch.float32)
    with _raises(ValueError, f"partly NaN observation at (b, t) = {(i, t)}; a missing measurement"):
        pf.filter(_window(obs))


_known_names = st.sampled_from(SCHEMES)


@INVALID
@given(name=st.text(min_size=0, max_size=12).filter(lambda s: s not in resampler_names()))
def test_unknown_resampler_name(name) -> None:
    fragment = f"unknown resampler {name!r}; known: "
    with _raises(ValueError, fragment):
        Resampler(name)
    dynamics, measurement, prior = known_linear_gaussian(_params(2, 2))
    with _raises(ValueError, fragment):
        build_filter(dynamics=dynamics, measurement=measurement, prior=prior, num_particles=3, resampler=name)
    with _raises(ValueError, fragment):
        nf_dpf(2, 2, prior, num_particles=3, resampler=name)


@INVALID
@given(
    threshold=st.one_of(st.floats(max_value=-1e-12, allow_infinity=True), st.just(math.nan)),
    scheme=_known_names,
)
def test_negative_ess_threshold(threshold, scheme) -> None:
    fragment = f"ess_threshold must be >= 0, got {threshold}"
    with _raises(ValueError, fragment):
        Resampler(scheme, ess_threshold=threshold)
    prior = GaussianPrior(torch.zeros(2), torch.eye(2))
    with _raises(ValueError, fragment):
        nf_dpf(2, 2, prior, num_particles=3, resampler=scheme, ess_threshold=threshold)


@INVALID
@given(
    alpha=st.one_of(
        st.floats(max_value=0.0, allow_infinity=True),
        st.floats(min_value=1.0, exclude_min=True, allow_infinity=True),
        st.just(math.nan),
    ),
    scheme=_known_names,
)
def test_soft_alpha_outside_unit_interval(alpha, scheme) -> None:
    with _raises(ValueError, f"soft_alpha must lie in (0, 1], got {alpha}"):
        Resampler(scheme, soft_alpha=alpha)


@INVALID
@given(window_length=st.integers(max_value=0))
def test_window_length_below_one(window_length) -> None:
    stream = TensorDict({"observation": torch.zeros(1, 20, 2)}, [1, 20])
    fragment = f"window_length must be an integer >= 1, got {window_length!r}"
    with _raises(ValueError, fragment):
        RollingWindows(stream, window_length)
    pf = _nf(2, 2, 3, torch.float32)
    with _raises(ValueError, fragment):
        OnlineLearner(pf, "ol_dpf", make_optimizer(pf.parameters()), window_length=window_length)


def test_non_integer_window_length() -> None:
    stream = TensorDict({"observation": torch.zeros(1, 20, 2)}, [1, 20])
    with _raises(ValueError, "window_length must be an integer >= 1, got 2.5"):
        RollingWindows(stream, 2.5)


@INVALID
@given(window_length=st.integers(2, 12), data=st.data())
def test_stream_shorter_than_one_window(window_length, data) -> None:
    steps = data.draw(st.integers(1, window_length - 1))
    pf = _nf(2, 2, 3, torch.float32)
    learner = OnlineLearner(pf, "ol_dpf", make_optimizer(pf.parameters()), window_length=window_length)
    stream = TensorDict({"observation": torch.zeros(1, steps, 2)}, [1, steps])
    with _raises(ValueError, f"stream of {steps} steps is shorter than one window ({window_length})"):
        learner.run(stream)


# --- input checks added after these tests found the gaps ------------------------------------------


def test_particles_of_the_wrong_dtype_are_named() -> None:
    pf = _bootstrap(2, 2, 5, torch.float32)
    particles = _bootstrap(2, 2, 5, torch.float64).init_particles(1)
    with _raises(ValueError, "particles"):
        pf.filter(_window(torch.zeros(1, 3, 2)), particles)


def test_particles_without_log_weight_are_named() -> None:
    pf = _bootstrap(2, 2, 5, torch.float32)
    particles = TensorDict({"x": torch.zeros(1, 5, 2)}, [1, 5])
    with _raises(KeyError, "log_weight"):
        pf.filter(_window(torch.zeros(1, 3, 2)), particles)


def test_non_finite_carried_particles_are_rejected() -> None:
    pf = _bootstrap(2, 2, 5, torch.float32)
    particles = pf.init_particles(1)
    particles["x"][0, 0, 0] = math.nan
    with _raises(ValueError, "particles"):
        pf.filter(_window(torch.zeros(1, 3, 2)), particles)


def test_boolean_window_length_is_rejected() -> None:
    stream = TensorDict({"observation": torch.zeros(1, 20, 2)}, [1, 20])
    with _raises(ValueError, "window_length must be an integer >= 1, got True"):
        RollingWindows(stream, True)
