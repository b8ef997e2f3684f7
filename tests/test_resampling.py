"""Tests of the resampling schemes and the Resampler module (oldpf_td.modules.resampling).

Monte Carlo checks repeat one weight vector over many rows (the schemes are
vectorised over the batch, so ``B`` rows are ``B`` independent draws) and bound
the error by a few standard errors computed from the draws themselves.
"""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

from oldpf_td.modules.resampling import (
    Resampler,
    effective_sample_size,
    get_resampler,
    resampler_names,
)

pytestmark = pytest.mark.usefixtures("single_thread")

F64 = torch.float64
# The built-in schemes. Hard-coded rather than ``resampler_names()`` at collection:
# the ``register_resampler`` doctest registers an extra scheme in the same process.
SCHEMES = ("multinomial", "residual", "stratified", "systematic")
LOW_VARIANCE = ("residual", "stratified", "systematic")

# A non-uniform weight vector with non-integer expected counts N w_i (except N w_0 = 3).
WEIGHTS = torch.tensor([0.3, 0.02, 0.15, 0.07, 0.01, 0.2, 0.05, 0.12, 0.035, 0.045], dtype=F64)
N = WEIGHTS.numel()
REPEATS = 20_000  # rows: independent draws of the same weights


@pytest.fixture(autouse=True)
def _seed() -> None:
    torch.manual_seed(0)


def _counts(index: torch.Tensor, n: int) -> torch.Tensor:
    """Offspring counts ``(B, n)`` from ancestor indices ``(B, M)``."""
    counts = torch.zeros(index.shape[0], n, dtype=F64)
    return counts.scatter_add_(1, index, torch.ones_like(index, dtype=F64))


def _repeated_counts(scheme: str) -> torch.Tensor:
    log_weight = WEIGHTS.log().expand(REPEATS, N).contiguous()
    return _counts(get_resampler(scheme)(log_weight), N)


def _particles(x: torch.Tensor, log_weight: torch.Tensor, **extra: torch.Tensor) -> TensorDict:
    """A root TensorDict ``[B]`` holding candidate particles ``[B, N]``."""
    b, n = log_weight.shape
    candidates = TensorDict({"x": x, "log_weight": log_weight, **extra}, batch_size=[b, n])
    return TensorDict({"candidates": candidates}, batch_size=[b])


def _uniform_over(k: torch.Tensor, n: int) -> torch.Tensor:
    """Normalised log-weights, uniform over the first ``k[b]`` particles of row ``b``: ESS = k[b]."""
    alive = torch.arange(n)[None, :] < k[:, None]
    log_weight = torch.where(alive, 0.0, -math.inf).to(F64)
    return log_weight - torch.logsumexp(log_weight, -1, keepdim=True)


def test_builtin_schemes_are_registered() -> None:
    assert set(SCHEMES) <= set(resampler_names())
    assert resampler_names() == sorted(resampler_names())


# --------------------------------------------------------------------------- schemes


@pytest.mark.parametrize("scheme", SCHEMES)
def test_scheme_is_unbiased(scheme: str) -> None:
    counts = _repeated_counts(scheme)
    assert torch.equal(counts.sum(-1), torch.full((REPEATS,), float(N), dtype=F64))
    mean = counts.mean(0)
    standard_error = (counts.var(0) / REPEATS).sqrt()
    # 5 standard errors over 10 particles: a false alarm has probability < 1e-5. Where a
    # scheme's count is deterministic (systematic/residual at N w_0 = 3) the variance is
    # zero and the mean must be exact (up to float rounding).
    assert torch.all((mean - N * WEIGHTS).abs() <= 5 * standard_error + 1e-9), (mean, N * WEIGHTS)


def test_multinomial_count_variance_matches_theory() -> None:
    counts = _repeated_counts("multinomial")
    expected = N * WEIGHTS * (1 - WEIGHTS)
    squared = (counts - counts.mean(0)).square()
    # Per-particle sample variances: relative standard error about sqrt(kurtosis / B),
    # estimated from the squared deviations themselves.
    assert torch.all((squared.mean(0) - expected).abs() <= 5 * squared.std(0) / math.sqrt(REPEATS))


def _stratified_variance(weights: torch.Tensor) -> torch.Tensor:
    """Exact count variance of stratified resampling.

    Stratum ``j`` draws one uniform in ``[j/N, (j+1)/N)``; it picks particle ``i`` with
    probability ``p_ij = N * |[C_{i-1}, C_i) ∩ [j/N, (j+1)/N)|``, independently over strata,
    so ``Var(count_i) = sum_j p_ij (1 - p_ij)``.
    """
    n = weights.numel()
    upper = torch.cumsum(weights, 0)
    lower = upper - weights
    edges = torch.arange(n + 1, dtype=F64) / n
    overlap = torch.minimum(upper[:, None], edges[None, 1:]) - torch.maximum(lower[:, None], edges[None, :-1])
    p = n * overlap.clamp_min(0.0)
    return (p * (1 - p)).sum(1)


def _systematic_variance(weights: torch.Tensor, grid: int = 200_000) -> torch.Tensor:
    """Count variance of systematic resampling, by quadrature over its one uniform ``u``.

    Particle ``i`` gets the grid points ``(j + u) / N`` in ``[C_{i-1}, C_i)``: a count of
    ``ceil(N C_i - u) - ceil(N C_{i-1} - u)``, piecewise constant in ``u``, so midpoints of
    ``grid`` cells give the variance to about ``1 / grid``.
    """
    n = weights.numel()
    upper = torch.cumsum(weights, 0)
    lower = upper - weights
    u = (torch.arange(grid, dtype=F64)[:, None] + 0.5) / grid
    counts = torch.ceil(n * upper - u) - torch.ceil(n * lower - u)
    return counts.var(0, correction=0)


def _residual_variance(weights: torch.Tensor) -> torch.Tensor:
    """Exact count variance of residual resampling: ``floor(N w) + Multinomial(R, r / R)``."""
    n = weights.numel()
    remainder = n * weights - torch.floor(n * weights)
    total = remainder.sum()
    p = remainder / total
    return total * p * (1 - p)


@pytest.mark.parametrize("scheme", LOW_VARIANCE)
def test_low_variance_schemes_beat_multinomial(scheme: str) -> None:
    counts = _repeated_counts(scheme)
    per_row = (counts - counts.mean(0)).square().sum(-1)  # its mean is the summed variance
    summed, standard_error = per_row.mean(), per_row.std() / math.sqrt(REPEATS)
    multinomial = (N * WEIGHTS * (1 - WEIGHTS)).sum()  # 8.22 for these weights
    assert summed + 5 * standard_error < multinomial
    exact = {
        "systematic": _systematic_variance,
        "stratified": _stratified_variance,
        "residual": _residual_variance,
    }[scheme]
    # The exact variance of the weights the scheme sees: their softmax. N w = 3 and 2 sit on
    # residual resampling's knife-edge, where a last-bit rounding of the softmax (seen on an
    # AVX2 CPU: 2.999999999999999) turns a deterministic copy into a residual draw: exact 2.5
    # in real arithmetic, 4.32 there. Systematic (1.6) and stratified (2.5) do not move.
    seen = torch.softmax(WEIGHTS.log(), -1)
    assert abs(summed - exact(seen).sum()) <= 5 * standard_error


@pytest.mark.parametrize("scheme", SCHEMES)
@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_indices_are_valid(scheme: str, dtype: torch.dtype) -> None:
    b, n = 64, 37
    log_weight = 30 * torch.randn(b, n, dtype=dtype)  # very peaked rows, some nearly degenerate
    log_weight[:8] = 0.0  # uniform rows
    log_weight[8:16, ::2] = -math.inf  # half of the particles impossible
    log_weight = torch.log_softmax(log_weight, -1)
    index = get_resampler(scheme)(log_weight)
    assert index.dtype == torch.long
    assert index.shape == (b, n)
    assert bool(((index >= 0) & (index < n)).all())
    assert not bool((index[8:16] % 2 == 0).any()), "a zero-weight particle was selected"


@pytest.mark.parametrize("scheme", SCHEMES)
def test_single_particle(scheme: str) -> None:
    assert torch.equal(
        get_resampler(scheme)(torch.zeros(5, 1, dtype=F64)), torch.zeros(5, 1, dtype=torch.long)
    )


@pytest.mark.parametrize("scheme", SCHEMES)
@pytest.mark.parametrize("alive", [0, 3, 7])
def test_degenerate_weights_select_the_only_particle(scheme: str, alive: int) -> None:
    b, n = 100, 8
    log_weight = torch.full((b, n), -math.inf, dtype=F64)
    log_weight[:, alive] = 0.0
    index = get_resampler(scheme)(log_weight)
    assert torch.equal(index, torch.full((b, n), alive, dtype=torch.long))


# --------------------------------------------------------------------------- effective sample size


def test_effective_sample_size_by_hand() -> None:
    log_weight = 2 * torch.randn(6, 20, dtype=F64) + 5  # unnormalised on purpose
    w = torch.softmax(log_weight, -1)
    expected = 1 / w.square().sum(-1)
    torch.testing.assert_close(effective_sample_size(log_weight), expected, rtol=1e-12, atol=0)
    torch.testing.assert_close(effective_sample_size(log_weight - 100.0), expected, rtol=1e-12, atol=0)
    torch.testing.assert_close(
        effective_sample_size(_uniform_over(torch.tensor([1, 4, 20]), 20)),
        torch.tensor([1.0, 4.0, 20.0], dtype=F64),
    )


# --------------------------------------------------------------------------- Resampler


def test_threshold_one_resamples_every_row() -> None:
    log_weight = _uniform_over(torch.tensor([10, 10, 9, 1]), 10)  # even uniform rows (ESS = N)
    td = Resampler("systematic", ess_threshold=1.0)(_particles(torch.randn(4, 10, 2, dtype=F64), log_weight))
    assert td["resampled"].tolist() == [True] * 4
    torch.testing.assert_close(td["ess"], torch.tensor([10.0, 10.0, 9.0, 1.0], dtype=F64))
    assert torch.equal(td["particles", "log_weight"], torch.full((4, 10), -math.log(10), dtype=F64))


def test_threshold_zero_never_resamples() -> None:
    log_weight = _uniform_over(torch.tensor([10, 3, 1]), 10)
    x = torch.randn(3, 10, 2, dtype=F64)
    td = Resampler("multinomial", ess_threshold=0.0)(_particles(x, log_weight))
    assert td["resampled"].tolist() == [False] * 3
    torch.testing.assert_close(td["ess"], torch.tensor([10.0, 3.0, 1.0], dtype=F64))
    assert torch.equal(td["particles", "x"], x)
    assert torch.equal(td["particles", "log_weight"], log_weight)


@pytest.mark.parametrize("scheme", SCHEMES)
@pytest.mark.parametrize("threshold", [0.45, 0.75])
def test_adaptive_threshold_resamples_exactly_the_low_ess_rows(scheme: str, threshold: float) -> None:
    n = 10
    k = torch.tensor([1, 2, 4, 5, 6, 7, 8, 10, 3])  # ESS = k; thresholds 4.5 and 7.5 fall between
    log_weight = _uniform_over(k, n)
    x = torch.randn(len(k), n, 3, dtype=F64)
    ident = torch.arange(n).expand(len(k), n).clone()
    td = Resampler(scheme, ess_threshold=threshold)(_particles(x, log_weight, id=ident))
    low = k < threshold * n
    assert td["resampled"].tolist() == low.tolist()
    torch.testing.assert_close(td["ess"], k.to(F64))
    out = td["particles"]
    # Resampled rows: uniform weights, and only particles that had mass were selected.
    assert torch.equal(out["log_weight"][low], torch.full((int(low.sum()), n), -math.log(n), dtype=F64))
    assert bool((out["id"][low] < k[low, None]).all())
    # The other rows are untouched.
    assert torch.equal(out["log_weight"][~low], log_weight[~low])
    assert torch.equal(out["x"][~low], x[~low])
    assert torch.equal(out["id"][~low], ident[~low])


@pytest.mark.parametrize("threshold", [1.0, 0.5])
def test_every_leaf_is_gathered(threshold: float) -> None:
    b, n = 6, 12
    log_weight = torch.log_softmax(3 * torch.randn(b, n, dtype=F64), -1)
    x = torch.randn(b, n, 2, dtype=F64)
    extra = torch.randn(b, n, 4, 5, dtype=F64)
    ident = torch.arange(n).expand(b, n).clone()
    nested = TensorDict({"v": 10 * x[..., 0], "flag": ident % 2 == 0}, batch_size=[b, n])
    td = Resampler("stratified", ess_threshold=threshold)(
        _particles(x, log_weight, id=ident, extra=extra, nested=nested)
    )
    out = td["particles"]
    assert out.batch_size == (b, n)
    a = out["id"]  # ancestors: the id leaf followed its particle
    assert a.dtype == torch.long
    assert torch.equal(out["x"], x.gather(1, a[..., None].expand(b, n, 2)))
    assert torch.equal(out["extra"], extra.gather(1, a[:, :, None, None].expand(b, n, 4, 5)))
    assert torch.equal(out["nested", "v"], 10 * out["x"][..., 0])
    assert torch.equal(out["nested", "flag"], a % 2 == 0)


def test_resampled_values_carry_gradients_but_uniform_weights_do_not() -> None:
    b, n = 8, 16
    x = torch.randn(b, n, 2, dtype=F64, requires_grad=True)
    log_weight = torch.log_softmax(2 * torch.randn(b, n, dtype=F64), -1).requires_grad_(True)
    ident = torch.arange(n).expand(b, n).clone()
    out = Resampler("multinomial", ess_threshold=1.0)(_particles(x, log_weight, id=ident))["particles"]
    (grad_x,) = torch.autograd.grad(out["x"].sum(), x)
    # d sum(out_x) / d in_x[b, j] is the number of offspring of particle j: nonzero exactly
    # for the selected ancestors.
    counts = _counts(out["id"], n)
    assert torch.equal(grad_x, counts[..., None].expand(b, n, 2))
    assert bool((counts > 0).any()) and bool((counts == 0).any())
    # The uniform weights after (non-soft) resampling are constants.
    assert not out["log_weight"].requires_grad


def test_adaptive_resampling_weight_gradients() -> None:
    n = 10
    k = torch.tensor([2, 10, 3, 9])  # rows 0 and 2 are resampled at threshold 0.5
    log_weight = _uniform_over(k, n).requires_grad_(True)
    out = Resampler("systematic", ess_threshold=0.5)(_particles(torch.randn(4, n, 1, dtype=F64), log_weight))
    new = out["particles", "log_weight"]
    finite = torch.isfinite(new)
    (grad,) = torch.autograd.grad(new[finite].sum(), log_weight)
    resampled = out["resampled"]
    assert resampled.tolist() == [True, False, True, False]
    assert bool((grad[resampled] == 0).all()), "uniform weights after resampling must carry no gradient"
    assert torch.equal(grad[~resampled], torch.isfinite(log_weight[~resampled]).to(F64))


@pytest.mark.parametrize("scheme", SCHEMES)
def test_soft_resampling_importance_weights(scheme: str) -> None:
    alpha, b, n = 0.5, 5_000, 200
    gen = torch.Generator().manual_seed(3)
    log_w = torch.log_softmax(1.5 * torch.randn(n, generator=gen, dtype=F64), -1)
    # Values correlated with the weights, so that the weighting matters (see "Power").
    values = (log_w - log_w.mean()) / log_w.std() + 0.5 * torch.randn(n, generator=gen, dtype=F64)
    target = (log_w.exp() * values).sum()  # the input weighted mean
    log_weight = log_w.expand(b, n).clone().requires_grad_(True)
    ident = torch.arange(n).expand(b, n).clone()
    x = values[None, :, None].expand(b, n, 1).clone()
    resampler = Resampler(scheme, ess_threshold=1.0, soft_alpha=alpha)
    out = resampler(_particles(x, log_weight, id=ident))["particles"]
    a = out["id"]

    # The kept weights are the importance ratios w_a / q_a, q = alpha w + (1 - alpha) / N.
    log_q = torch.logaddexp(log_w + math.log(alpha), torch.tensor(math.log((1 - alpha) / n), dtype=F64))
    ratio = (log_w - log_q)[a]
    torch.testing.assert_close(out["log_weight"], torch.log_softmax(ratio, -1).detach(), rtol=0, atol=1e-12)

    # Gradients reach the input log-weights.
    estimate = (out["log_weight"].exp() * out["x"][..., 0]).sum(-1)
    (grad,) = torch.autograd.grad(estimate.sum(), log_weight)
    assert bool(torch.isfinite(grad).all()) and float(grad.abs().sum()) > 0

    # Unbiasedness. Each ancestor is marginally distributed as q, so the unnormalised
    # estimator mean(r x_a) with r = exp(ratio) is exactly unbiased for the weighted mean.
    r = ratio.exp()
    unnormalised = (r * values[a]).mean(-1)
    se = unnormalised.std() / math.sqrt(b)
    assert abs(unnormalised.mean() - target) <= 5 * se
    # The library's estimate is self-normalised, sum(r x_a) / sum(r): biased by O(1/N).
    # Since E[mean(r x_a) - target mean(r)] = 0, its bias is
    # E[(mean(r x_a) - target mean(r)) (1 / mean(r) - 1)], bounded (Cauchy-Schwarz) by the
    # product of the root mean squares below, estimated from the same draws.
    r_bar = r.mean(-1)
    bias_bound = (unnormalised - target * r_bar).square().mean().sqrt() * (
        1 / r_bar - 1
    ).square().mean().sqrt()
    tolerance = 5 * estimate.std() / math.sqrt(b) + bias_bound
    assert abs(estimate.mean().detach() - target) <= tolerance
    # Power: without the importance correction the estimate would be the mean under q.
    uncorrected = (log_q.exp() * values).sum()
    assert abs(uncorrected - target) > 10 * tolerance, (uncorrected, target, tolerance)


# --------------------------------------------------------------------------- errors


def test_unknown_scheme_lists_the_known_names() -> None:
    with pytest.raises(ValueError, match="unknown resampler 'nope'") as info:
        get_resampler("nope")
    for name in SCHEMES:
        assert name in str(info.value)
    with pytest.raises(ValueError, match="systematic"):
        Resampler("nope")


@pytest.mark.parametrize("threshold", [-0.1, -1.0, math.nan])
def test_bad_ess_threshold(threshold: float) -> None:
    with pytest.raises(ValueError, match="ess_threshold"):
        Resampler("systematic", ess_threshold=threshold)


@pytest.mark.parametrize("alpha", [0.0, -0.5, 1.5, math.nan])
def test_bad_soft_alpha(alpha: float) -> None:
    with pytest.raises(ValueError, match="soft_alpha"):
        Resampler("systematic", soft_alpha=alpha)


def test_soft_alpha_one_is_plain_resampling() -> None:
    log_weight = torch.log_softmax(torch.randn(3, 7, dtype=F64), -1)
    resampler = Resampler("systematic", ess_threshold=1.0, soft_alpha=1.0)
    out = resampler(_particles(torch.randn(3, 7, 1, dtype=F64), log_weight))
    torch.testing.assert_close(out["particles", "log_weight"], torch.full((3, 7), -math.log(7), dtype=F64))


# --- adaptive resampling inverts the CDF only where a row resamples ----------------------------


def _adaptive_run(
    scheme: str, log_weight: torch.Tensor, seed: int, **options
) -> tuple[TensorDict, torch.Tensor]:
    torch.manual_seed(seed)
    x = torch.randn(*log_weight.shape, 2, dtype=log_weight.dtype)
    out = Resampler(scheme, ess_threshold=0.5, **options)(_particles(x, log_weight))
    return out.select("particles", "ess", "resampled"), torch.get_rng_state()


@pytest.mark.parametrize("scheme", ["multinomial", "stratified", "systematic"])
@pytest.mark.parametrize("options", [{}, {"soft_alpha": 0.5}])
def test_adaptive_resampling_skips_the_rows_that_keep_their_particles_bit_identically(
    scheme, options, monkeypatch
) -> None:
    """Against the full scheme run on every row (the split disabled): the same particles,
    weights and flags to the bit, and the random stream left where the full scheme leaves it."""
    from oldpf_td.modules import resampling

    gen = torch.Generator().manual_seed(5)
    concentration = torch.linspace(0.1, 4.0, 16, dtype=F64)[:, None]  # ESS from ~N down to ~1
    log_weight = torch.log_softmax(concentration * torch.randn(16, 40, generator=gen, dtype=F64), -1)
    inverted: list[int] = []  # the rows each inversion of the CDF had
    invert = resampling._invert_cdf

    def counting(lw: torch.Tensor, u: torch.Tensor, *weight: torch.Tensor | None) -> torch.Tensor:
        inverted.append(lw.shape[0])
        return invert(lw, u, *weight)

    monkeypatch.setattr(resampling, "_invert_cdf", counting)
    split, split_state = _adaptive_run(scheme, log_weight, 11, **options)
    rows = int(split["resampled"].sum())
    assert 0 < rows < 16 and inverted == [rows]  # only the due rows were inverted
    monkeypatch.setattr(resampling, "_SPLIT_SCHEMES", {})
    full, full_state = _adaptive_run(scheme, log_weight, 11, **options)
    assert inverted[1:] == [16]
    assert (split == full).all() and torch.equal(split_state, full_state)
    # A step where no row resamples draws the uniforms and inverts nothing.
    uniform = torch.full((4, 40), -math.log(40), dtype=F64)
    _, full_state = _adaptive_run(scheme, uniform, 11)
    monkeypatch.undo()
    monkeypatch.setattr(resampling, "_invert_cdf", counting)
    inverted.clear()
    _, state = _adaptive_run(scheme, uniform, 11)
    assert inverted == [] and torch.equal(state, full_state)


@pytest.mark.parametrize("fused", [None, False])
def test_an_adaptive_filter_is_bit_identical_with_and_without_the_skip(
    fused, monkeypatch, true_filter, lgssm, observations, window
) -> None:
    from oldpf_td.modules import resampling

    params = lgssm(2, 2)
    pf = true_filter(params, 64, resampler="systematic", ess_threshold=0.5)
    pf.fused = fused
    data = window(observations(params, 30), copies=6)

    def run() -> tuple[TensorDict, TensorDict]:
        return pf.filter(data, generator=torch.Generator().manual_seed(2))

    outputs, particles = run()
    assert 0.0 < outputs["resampled"].float().mean() < 1.0
    monkeypatch.setattr(resampling, "_SPLIT_SCHEMES", {})
    full_outputs, full_particles = run()
    assert (full_outputs == outputs).all() and (full_particles == particles).all()


@pytest.mark.parametrize("mode", ["values", "stop_gradient"])
@pytest.mark.parametrize("record", [False, True])
def test_a_step_where_no_row_is_due_keeps_the_candidates_without_indices(mode, record) -> None:
    """No row below the threshold: no indices (no gather), the weights as they are, no flag,
    zero ancestor log-probabilities; the uniforms still drawn, as the full scheme draws them."""
    scheme = "multinomial" if record else "systematic"
    resampler = Resampler(scheme, ess_threshold=0.5, record_ancestor_log_prob=record)
    log_weight = torch.log_softmax(0.1 * torch.randn(3, 40, dtype=F64), -1)  # ESS near N
    state = torch.get_rng_state()
    ess, index, new_log_weight, resampled, ancestor_log_prob = resampler.draw(log_weight, mode)
    assert index is None and new_log_weight is log_weight and not resampled.any()
    assert torch.equal(ess, effective_sample_size(log_weight))
    assert (ancestor_log_prob is not None) == record
    if record:
        assert torch.equal(ancestor_log_prob, torch.zeros(3, dtype=F64))
    torch.set_rng_state(state)
    get_resampler(scheme)(log_weight)
    assert torch.equal(torch.get_rng_state(), _state_after(resampler, log_weight, mode, state))


def _state_after(
    resampler: Resampler, log_weight: torch.Tensor, mode: str, state: torch.Tensor
) -> torch.Tensor:
    """The generator's state after ``resampler.draw`` from ``state``."""
    torch.set_rng_state(state)
    resampler.draw(log_weight, mode)
    return torch.get_rng_state()


@pytest.mark.parametrize("mode", ["values", "stop_gradient"])
def test_skipping_the_steps_that_keep_their_particles_keeps_outputs_and_gradients(
    mode, monkeypatch, true_filter, lgssm, observations, window
) -> None:
    """One stream (a step either resamples or skips the gather): the outputs to the bit and the
    gradients of the summed log-evidence exactly as with every step's indices gathered (the skip
    disabled)."""
    from oldpf_td.modules import resampling
    from oldpf_td.modules.gradients import resampling_gradient_mode

    params = lgssm(2, 2)
    pf = true_filter(params, 64, resampler="systematic", ess_threshold=0.5)
    parameters = [p for p in pf.parameters() if p.is_floating_point()]
    for parameter in parameters:
        parameter.requires_grad_(True)
    data = window(observations(params, 30), copies=1)

    def run() -> tuple[TensorDict, list[torch.Tensor]]:
        with resampling_gradient_mode(mode):
            outputs, _ = pf.filter(data, generator=torch.Generator().manual_seed(2))
        grads = torch.autograd.grad(outputs["log_evidence"].sum(), parameters, allow_unused=True)
        return outputs.detach(), [g for g in grads if g is not None]

    scheme_indices = resampling.scheme_indices
    skipped = []

    def counting(scheme, log_weight, due=None, none_when_kept=False, weight=None):
        index = scheme_indices(scheme, log_weight, due, none_when_kept, weight)
        skipped.append(index is None)
        return index

    monkeypatch.setattr(resampling, "scheme_indices", counting)
    outputs, grads = run()
    assert 0.0 < outputs["resampled"].float().mean() < 1.0 and grads
    assert sum(skipped) == int((~outputs["resampled"]).sum())  # every step without a due row
    monkeypatch.setattr(
        resampling,
        "scheme_indices",
        # The full scheme, its CDF from a softmax of its own (not the ESS's weights).
        lambda scheme, log_weight, due=None, none_when_kept=False, weight=None: scheme_indices(
            scheme, log_weight, due
        ),
    )
    full_outputs, full_grads = run()
    assert (full_outputs == outputs).all()
    assert all(torch.equal(a, b) for a, b in zip(grads, full_grads))


@pytest.mark.parametrize("scheme", ["multinomial", "stratified", "systematic"])
@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_scheme_indices_from_the_ess_weights_equal_the_schemes_own(scheme, dtype) -> None:
    """The CDF summed from weights the caller has (the resampler's ESS softmax) gives the
    scheme's own indices to the bit, on every row, on the due rows only, and with a gradient."""
    from oldpf_td.modules.resampling import scheme_indices

    gen = torch.Generator().manual_seed(3)
    concentration = torch.linspace(0.1, 5.0, 8, dtype=dtype)[:, None]
    log_weight = torch.log_softmax(concentration * torch.randn(8, 333, generator=gen, dtype=dtype), -1)
    log_weight.requires_grad_(True)
    weight = torch.softmax(log_weight, -1)
    due = torch.tensor([True, False, True, True, False, False, True, False])
    for rows in (None, due):
        torch.manual_seed(11)
        own = scheme_indices(get_resampler(scheme), log_weight, rows)
        torch.manual_seed(11)
        given = scheme_indices(get_resampler(scheme), log_weight, rows, weight=weight)
        assert torch.equal(own, given)


@pytest.mark.parametrize("scheme", ["multinomial", "stratified", "systematic"])
def test_scheme_indices_of_one_stream_read_its_flag_directly(scheme) -> None:
    """One stream (a one-element ``due``, read without a reduction or a search for the rows):
    due, the scheme's own indices; not due, ``None`` or the identity; the random stream advanced
    as the scheme advances it either way."""
    from oldpf_td.modules.resampling import scheme_indices

    log_weight = torch.log_softmax(3.0 * torch.randn(1, 50, generator=torch.Generator().manual_seed(2)), -1)
    torch.manual_seed(8)
    full = get_resampler(scheme)(log_weight)
    after = torch.get_rng_state()
    for due, none_when_kept in [(True, False), (True, True), (False, False), (False, True)]:
        torch.manual_seed(8)
        index = scheme_indices(get_resampler(scheme), log_weight, torch.tensor([due]), none_when_kept)
        assert torch.equal(torch.get_rng_state(), after)
        if due:
            assert torch.equal(index, full)
        elif none_when_kept:
            assert index is None
        else:
            assert torch.equal(index, torch.arange(50).unsqueeze(0))
