"""Tests of the entropy-regularised optimal transport resampler (oldpf_td.modules.transport and the
``ot`` scheme of oldpf_td.modules.resampling.Resampler), against exact references.

Exact references: the discrete OT plan by brute force over permutations (uniform to uniform) and
the monotone (quantile) coupling in one dimension (weighted to uniform, the exact OT plan of a
convex cost on the line); the weighted mean; finite differences; the Kalman filter.
"""

from __future__ import annotations

import itertools
import math
import warnings

import pytest
import torch
from tensordict import TensorDict

from oldpf_td.data.kalman import kalman_filter
from oldpf_td.data.lgssm import lgssm_params, simulate_lgssm
from oldpf_td.experiments.config_schema import FilterConfig
from oldpf_td.experiments.filters_from_config import resampling_gradient, transport_options
from oldpf_td.modules.filter import build_filter
from oldpf_td.modules.fused_step import fuse
from oldpf_td.modules.gradients import resampling_gradient_mode
from oldpf_td.modules.linear_gaussian import LGSSMParams, known_linear_gaussian
from oldpf_td.modules.priors import GaussianPrior
from oldpf_td.modules.resampling import (
    Resampler,
    ancestor_schemes,
    get_resampler,
    register_resampler,
    resampler_names,
)
from oldpf_td.modules.transport import OTOptions, _pairwise_cost, sinkhorn_log_plan, transport_cloud
from oldpf_td.objectives import OnlineELBOLoss

pytestmark = pytest.mark.usefixtures("single_thread")

F64 = torch.float64
TIGHT = dict(tolerance=1e-12, max_iterations=20_000)


@pytest.fixture(autouse=True)
def _seed() -> None:
    torch.manual_seed(0)


def _root(candidates: dict[str, torch.Tensor], log_weight: torch.Tensor) -> TensorDict:
    b, n = log_weight.shape
    inner = TensorDict({**candidates, "log_weight": log_weight}, batch_size=[b, n])
    return TensorDict({"candidates": inner}, batch_size=[b])


def _plan(x: torch.Tensor, log_weight: torch.Tensor, epsilon: float) -> torch.Tensor:
    options = OTOptions(epsilon=epsilon, scaling="none", **TIGHT)
    return sinkhorn_log_plan(_pairwise_cost(x, log_weight, "none"), log_weight, options).exp()


# --------------------------------------------------------------------------- exact references


def test_the_plan_converges_to_the_best_permutation_as_epsilon_goes_to_zero() -> None:
    """Uniform to uniform, N = 5: the exact OT plan is the cheapest of the 120 permutations
    (over N). The entropic plan's L1 distance to it falls with epsilon and is below 1e-6 at
    epsilon = 0.005 (measured 1e-20 there: the error decays like exp(-gap / epsilon), with a
    cost gap between the best two permutations of about 0.4 here)."""
    n = 5
    x = torch.randn(1, n, 2, dtype=F64)
    cost = _pairwise_cost(x, torch.zeros(1, n, dtype=F64), "none")[0]
    best = min(itertools.permutations(range(n)), key=lambda p: sum(cost[i, p[i]].item() for i in range(n)))
    exact = torch.zeros(n, n, dtype=F64)
    exact[range(n), best] = 1.0 / n
    log_weight = torch.full((1, n), -math.log(n), dtype=F64)
    errors = [(_plan(x, log_weight, eps)[0] - exact).abs().sum().item() for eps in (0.5, 0.1, 0.02, 0.005)]
    assert errors == sorted(errors, reverse=True)
    assert errors[-1] < 1e-6


def _quantile_coupling(x: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """The exact OT plan ``(N, N)`` on the line from ``weight`` at ``x`` ``(N,)`` to uniform on
    the same points: the overlaps of the sorted weights' CDF intervals with those of 1/N."""
    n = x.numel()
    order = x.argsort()
    upper = weight[order].cumsum(0)
    lower = upper - weight[order]
    target_upper = torch.arange(1, n + 1, dtype=F64) / n
    overlap = torch.minimum(upper[:, None], target_upper[None, :]) - torch.maximum(
        lower[:, None], target_upper[None, :] - 1.0 / n
    )
    plan = torch.zeros(n, n, dtype=F64)
    plan[order[:, None], order[None, :]] = overlap.clamp_min(0.0)
    return plan


@pytest.mark.parametrize("seed", [1, 2])
def test_the_plan_converges_to_the_quantile_coupling_in_one_dimension(seed: int) -> None:
    """Weighted to uniform, N = 6 on the line: the exact plan is the monotone coupling. With
    Sinkhorn converged to 1e-12 at each epsilon (no warning), the L1 distance falls with epsilon
    and is below 0.05 at epsilon = 0.003 (measured 0.017 for seed 1, 2e-9 for seed 2: where a
    CDF boundary of the weights nearly meets one of 1/N, the exact plan splits a particle and
    the entropic one blurs the split over a width of order epsilon, so the error falls about
    linearly there and exponentially elsewhere)."""
    gen = torch.Generator().manual_seed(seed)
    n = 6
    x = torch.randn(1, n, 1, dtype=F64, generator=gen)
    weight = torch.softmax(torch.randn(n, dtype=F64, generator=gen), 0)
    exact = _quantile_coupling(x[0, :, 0], weight)
    log_weight = weight.log()[None]
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        errors = [
            (_plan(x, log_weight, eps)[0] - exact).abs().sum().item() for eps in (0.3, 0.1, 0.03, 0.01, 0.003)
        ]
    assert errors == sorted(errors, reverse=True)
    assert errors[-1] < 0.05


@pytest.mark.filterwarnings("ignore:ot resampling. Sinkhorn did not reach:RuntimeWarning")  # capped at 20
@pytest.mark.parametrize("scaling", ["std", "diameter", "none", "per_coordinate"])
@pytest.mark.parametrize("epsilon", [0.01, 0.1, 1.0])
def test_the_new_cloud_has_the_weighted_mean_of_every_leaf(scaling: str, epsilon: float) -> None:
    """The barycentric projection keeps the weighted mean of every leaf, to float64 rounding
    (the plan's rows sum to the weights after the last update; 1e-12 is some 1e4 units of
    rounding on O(1) values summed over N^2 = 2,500 terms), whether or not Sinkhorn converged."""
    b, n = 4, 50
    leaves = {"x": torch.randn(b, n, 3, dtype=F64), "h": torch.randn(b, n, 2, 2, dtype=F64)}
    log_weight = torch.log_softmax(2.0 * torch.randn(b, n, dtype=F64), -1)
    out = Resampler("ot", 1.0, epsilon=epsilon, scaling=scaling, max_iterations=20)(_root(leaves, log_weight))
    weight = log_weight.exp()
    for key, value in leaves.items():
        expected = torch.einsum("bn,bn...->b...", weight, value)
        torch.testing.assert_close(out["particles", key].mean(1), expected, rtol=0, atol=1e-12)
    assert torch.equal(out["particles", "log_weight"], torch.full((b, n), -math.log(n), dtype=F64))


def test_per_coordinate_scaling_is_the_plain_cost_of_the_standardised_cloud() -> None:
    """Reference: ``per_coordinate`` is the unscaled cost on the cloud with each coordinate divided
    by ``sqrt(d)`` times its unweighted (population) standard deviation, computed here by hand; the
    plan moves the original cloud."""
    b, n, d = 3, 40, 4
    x = torch.randn(b, n, d, dtype=F64) * torch.tensor([1e3, 10.0, 1.0, 1e-2], dtype=F64)
    log_weight = torch.log_softmax(2.0 * torch.randn(b, n, dtype=F64), -1)
    centred = x - x.sum(1, keepdim=True) / n
    z = x / (d * centred.square().sum(1, keepdim=True) / n).sqrt()
    options = dict(epsilon=0.3, **TIGHT)
    reference = transport_cloud({"x": z, "moved": x}, log_weight, OTOptions(scaling="none", **options))
    out = transport_cloud({"x": x}, log_weight, OTOptions(scaling="per_coordinate", **options))
    torch.testing.assert_close(out["x"], reference["moved"], rtol=1e-10, atol=1e-10)


def test_per_coordinate_scaling_is_equivariant_to_each_coordinates_units() -> None:
    """A coordinate rescaled and shifted (new units) leaves the ``per_coordinate`` plan as it was:
    the new cloud is the old one in the new units; a constant coordinate (zero spread) stays
    constant, to the tolerance. With
    uniform weights in one dimension it is the ``std`` scaling."""
    b, n = 2, 30
    x = torch.randn(b, n, 3, dtype=F64)
    x[..., 2] = 7.0
    log_weight = torch.log_softmax(torch.randn(b, n, dtype=F64), -1)
    options = OTOptions(epsilon=0.3, scaling="per_coordinate", **TIGHT)
    units = torch.tensor([1e4, 1e-3, 1.0], dtype=F64)
    shift = torch.tensor([-5e3, 2.0, 0.0], dtype=F64)
    out = transport_cloud({"x": x}, log_weight, options)["x"]
    moved = transport_cloud({"x": x * units + shift}, log_weight, options)["x"]
    torch.testing.assert_close(moved, out * units + shift, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(out[..., 2], torch.full((b, n), 7.0, dtype=F64), rtol=0, atol=1e-9)
    line = x[..., :1]
    uniform = torch.full((b, n), -math.log(n), dtype=F64)
    per_coordinate = transport_cloud({"x": line}, uniform, options)["x"]
    std = transport_cloud({"x": line}, uniform, OTOptions(epsilon=0.3, scaling="std", **TIGHT))["x"]
    torch.testing.assert_close(per_coordinate, std, rtol=1e-10, atol=1e-10)


def test_per_coordinate_scaling_converges_where_the_weighted_std_collapses() -> None:
    """Degenerate weights (ESS 1.0007) on a cloud in mixed units (positions in the thousands, a
    rate in hundredths, as the tracking state): the weighted spread of ``std`` is near zero, its
    cost reaches 1e7 / epsilon, Sinkhorn stops at the cap unconverged and the projection leaves the
    cloud's hull (the column masses off 1 / N: particles scaled towards 0 or beyond the cloud; the
    tracking filter's speed 0 and its NaN turn rate). ``per_coordinate`` converges, within it."""
    n = 100
    scales = torch.tensor([1e3, 1e3, 10.0, 10.0, 1e-2], dtype=F64)
    x = torch.randn(1, n, 5, dtype=F64) * scales
    logits = torch.full((1, n), -30.0, dtype=F64)
    logits[0, 0], logits[0, 1] = 0.0, -8.0
    log_weight = torch.log_softmax(logits, -1)
    low, high = x.amin(1, keepdim=True), x.amax(1, keepdim=True)
    low, high = low - 0.01 * (high - low), high + 0.01 * (high - low)  # the hull, 1% wider
    with pytest.warns(RuntimeWarning, match="did not reach"):
        std = transport_cloud({"x": x}, log_weight, OTOptions(0.3, max_iterations=1000, scaling="std"))
    assert not ((std["x"] >= low) & (std["x"] <= high)).all()
    options = OTOptions(0.3, max_iterations=1000, scaling="per_coordinate")
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        out = transport_cloud({"x": x}, log_weight, options)
    assert ((out["x"] >= low) & (out["x"] <= high)).all()


def test_a_large_epsilon_collapses_the_cloud_to_its_weighted_mean() -> None:
    """epsilon -> inf makes the plan the product of its marginals: every new particle at the
    weighted mean (measured spread 1e-4 of the old one at epsilon = 1e4)."""
    x = torch.randn(2, 20, 2, dtype=F64)
    log_weight = torch.log_softmax(torch.randn(2, 20, dtype=F64), -1)
    moved = transport_cloud({"x": x}, log_weight, OTOptions(epsilon=1e4))["x"]
    assert (moved.std(1) / x.std(1)).max().item() < 1e-3


# --------------------------------------------------------------------------- gradients


def _transport_loss(
    x: torch.Tensor, logits: torch.Tensor, gradient: str, scaling: str = "std"
) -> torch.Tensor:
    """A scalar of the transported cloud: a fixed random projection of its particles and of a
    second leaf made from them (so both leaves carry the gradient)."""
    log_weight = torch.log_softmax(logits, -1)
    options = OTOptions(epsilon=0.3, scaling=scaling, gradient=gradient, **TIGHT)
    moved = transport_cloud({"x": x, "h": x.sin()}, log_weight, options)
    projection = torch.linspace(-1.0, 1.0, moved["x"].numel(), dtype=F64).reshape(moved["x"].shape)
    return (moved["x"] * projection).sum() + (moved["h"] * projection.flip(-1)).square().sum()


@pytest.mark.parametrize("scaling", ["std", "per_coordinate"])
def test_autograd_and_implicit_gradients_agree_with_each_other_and_a_finite_difference(scaling: str) -> None:
    """float64, Sinkhorn to 1e-12: the two gradients agree to 1e-8 (relative; both solve the
    same fixed point, to the tolerance) and each matches central differences of step 1e-5 on
    every coordinate to 1e-6 (their truncation error is O(h^2) = 1e-10 times the third
    derivative, the rounding O(1e-16 / h) = 1e-11)."""
    x = torch.randn(2, 7, 2, dtype=F64)
    logits = torch.randn(2, 7, dtype=F64)
    grads = {}
    for gradient in ("autograd", "implicit"):
        xv, lv = x.clone().requires_grad_(), logits.clone().requires_grad_()
        grads[gradient] = torch.autograd.grad(_transport_loss(xv, lv, gradient, scaling), (xv, lv))
    for auto, implicit in zip(grads["autograd"], grads["implicit"], strict=True):
        torch.testing.assert_close(implicit, auto, rtol=1e-8, atol=1e-10)
    h = 1e-5
    for which, value in enumerate((x, logits)):
        numeric = torch.zeros_like(value)
        for index in itertools.product(*map(range, value.shape)):
            shifted = [x.clone(), logits.clone()]
            shifted[which][index] += h
            up = _transport_loss(*shifted, "autograd", scaling).item()
            shifted[which][index] -= 2 * h
            down = _transport_loss(*shifted, "autograd", scaling).item()
            numeric[index] = (up - down) / (2 * h)
        torch.testing.assert_close(grads["autograd"][which], numeric, rtol=1e-6, atol=1e-8)


def test_the_implicit_gradient_keeps_no_graph_of_the_iterations() -> None:
    """The implicit mode's graph holds the cost and one last update, not one node per
    iteration: its saved tensors do not grow with the iterations (autograd's do)."""
    x = torch.randn(1, 30, 2, dtype=F64, requires_grad=True)
    log_weight = torch.log_softmax(torch.randn(1, 30, dtype=F64), -1)

    def saved_numel(gradient: str, iterations: int) -> int:
        total = 0

        def pack(tensor: torch.Tensor) -> torch.Tensor:
            nonlocal total
            total += tensor.numel()
            return tensor

        options = OTOptions(epsilon=0.01, tolerance=1e-300, max_iterations=iterations, gradient=gradient)
        with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t), pytest.warns(RuntimeWarning):
            transport_cloud({"x": x}, log_weight, options)
        return total

    assert saved_numel("implicit", 50) == saved_numel("implicit", 5)
    assert saved_numel("autograd", 50) > 5 * saved_numel("autograd", 5)


# --------------------------------------------------------------------------- the Resampler


def test_rows_that_do_not_resample_keep_their_particles_bit_for_bit() -> None:
    """ESS-adaptive (threshold 0.5): rows with uniform weights (ESS = N) keep every leaf and
    their weights exactly; the degenerate rows are transported and equally weighted."""
    b, n = 4, 16
    leaves = {"x": torch.randn(b, n, 2), "h": torch.randn(b, n, 3)}
    log_weight = torch.log_softmax(torch.randn(b, n) * torch.tensor([[0.0], [4.0], [0.0], [4.0]]), -1)
    td = _root(leaves, log_weight)
    out = Resampler("ot", ess_threshold=0.5)(td)
    assert out["resampled"].tolist() == [False, True, False, True]
    for key in ("x", "h", "log_weight"):
        kept = out["particles", key][[0, 2]]
        assert torch.equal(kept, td["candidates", key][[0, 2]]), key
        assert not torch.equal(out["particles", key][[1, 3]], td["candidates", key][[1, 3]]), key
    assert torch.equal(out["particles", "log_weight"][[1, 3]], torch.full((2, n), -math.log(n)))


def test_a_row_transports_the_same_whatever_the_other_rows() -> None:
    """Converged rows are frozen: a row's result does not depend on the batch around it."""
    x = torch.randn(3, 12, 2, dtype=F64)
    log_weight = torch.log_softmax(
        torch.randn(3, 12, dtype=F64) * torch.tensor([[0.1], [1.0], [5.0]], dtype=F64), -1
    )
    options = OTOptions(epsilon=0.1)
    together = transport_cloud({"x": x}, log_weight, options)["x"]
    alone = transport_cloud({"x": x[1:2]}, log_weight[1:2], options)["x"]
    assert torch.equal(together[1:2], alone)


def test_every_leaf_is_transported_nested_ones_included() -> None:
    b, n = 2, 8
    x, h = torch.randn(b, n, 2), torch.randn(b, n, 4)
    log_weight = torch.log_softmax(torch.randn(b, n), -1)
    inner = TensorDict({"x": x, "memory": TensorDict({"h": h}, [b, n]), "log_weight": log_weight}, [b, n])
    out = Resampler("ot", 1.0)(TensorDict({"candidates": inner}, [b]))
    expected = transport_cloud({"x": x, "h": h}, log_weight, OTOptions())
    torch.testing.assert_close(out["particles", "memory", "h"], expected["h"])
    torch.testing.assert_close(out["particles", "x"], expected["x"])


def test_what_ot_cannot_do_is_refused_by_name() -> None:
    log_weight = torch.log_softmax(torch.randn(2, 5), -1)
    with pytest.raises(ValueError, match=r"'count' is torch\.int64"):
        Resampler("ot")(
            _root({"x": torch.randn(2, 5, 1), "count": torch.ones(2, 5, dtype=torch.long)}, log_weight)
        )
    with pytest.raises(ValueError, match="leaf 'x'"):
        Resampler("ot")(_root({"z": torch.randn(2, 5, 1)}, log_weight))
    with pytest.raises(ValueError, match="soft_alpha"):
        Resampler("ot", soft_alpha=0.5)
    with pytest.raises(ValueError, match="record_ancestor_log_prob"):
        Resampler("ot", record_ancestor_log_prob=True)
    with pytest.raises(ValueError, match=r"\['epsilon', 'ot_gradient'\] apply to the transport"):
        Resampler("systematic", epsilon=0.1, ot_gradient="implicit")
    for bad, match in [
        (dict(epsilon=0.0), "epsilon must be a float > 0"),
        (dict(epsilon=math.inf), "epsilon must be finite"),
        (dict(tolerance=-1.0), "tolerance must be a float > 0"),
        (dict(max_iterations=0), "max_iterations must be an integer >= 1"),
        (dict(scaling="var"), "scaling must be one of"),
        (dict(ot_gradient="exact"), "gradient must be one of"),
    ]:
        with pytest.raises(ValueError, match=match):
            Resampler("ot", **bad)
    with pytest.raises(ValueError, match="'ot' resampler transports the cloud"):
        get_resampler("ot")
    with pytest.raises(ValueError, match="transport resampler"):
        register_resampler("ot")
    with pytest.raises(ValueError, match="draws no ancestor indices"):
        Resampler("ot").draw(log_weight, "values")
    for mode in ("stop_gradient", "marginal"):
        with resampling_gradient_mode(mode), pytest.raises(ValueError, match=f"{mode!r} needs ancestor"):
            Resampler("ot")(_root({"x": torch.randn(2, 5, 1)}, log_weight))


def test_non_finite_particles_are_refused_not_carried() -> None:
    x = torch.randn(2, 5, 1)
    x[1, 3, 0] = math.nan
    with pytest.raises(ValueError, match=r"non-finite Sinkhorn potentials in rows \[1\]"):
        Resampler("ot", 1.0)(_root({"x": x}, torch.log_softmax(torch.randn(2, 5), -1)))


@pytest.mark.parametrize("gradient", ["autograd", "implicit"])
def test_dead_particles_transport_and_differentiate_finitely(gradient: str) -> None:
    """Zero weights (log-weight -inf, as after a hard constraint) take no part in the plan's rows:
    the new cloud, its mean and both gradients stay finite."""
    x = torch.randn(2, 6, 2, dtype=F64, requires_grad=True)
    logits = torch.randn(2, 6, dtype=F64)
    logits[:, :3] = -math.inf
    logits.requires_grad_()
    options = OTOptions(epsilon=0.3, gradient=gradient, **TIGHT)
    moved = transport_cloud({"x": x}, torch.log_softmax(logits, -1), options)["x"]
    moved.square().sum().backward()
    assert torch.isfinite(moved).all() and torch.isfinite(x.grad).all()
    assert torch.isfinite(logits.grad[:, 3:]).all()


def test_the_name_is_listed_and_the_index_schemes_are_apart() -> None:
    assert "ot" in resampler_names()
    assert "ot" not in ancestor_schemes()
    assert {"multinomial", "systematic"} <= set(ancestor_schemes())


# --------------------------------------------------------------------------- in the filter

PARAMS = lgssm_params(2, "pretrain", "paper", dtype=F64)


def _lgssm_filter(resampler: Resampler, num_particles: int = 50, **kwargs):
    dynamics, measurement, prior = known_linear_gaussian(PARAMS)
    return build_filter(
        dynamics=dynamics,
        measurement=measurement,
        prior=prior,
        num_particles=num_particles,
        resampler=resampler,
        **kwargs,
    )


def test_the_fused_step_declines_ot_and_the_generic_step_runs_it() -> None:
    pf = _lgssm_filter(Resampler("ot", 1.0))
    reason = fuse(
        pf.step,
        pf.observation_key,
        pf.outputs,
        ("estimate", "ess", "log_evidence", "resampled", "degenerate"),
        None,
    )
    assert reason == "the 'ot' resampler transports the cloud; the fused step gathers ancestors"
    with pytest.raises(ValueError, match="fused=True: the step cannot run fused: the 'ot' resampler"):
        _lgssm_filter(Resampler("ot"), fused=True).filter(
            TensorDict({"observation": torch.zeros(1, 2, 2, dtype=F64)}, [1, 2])
        )
    outputs, particles = pf.filter(TensorDict({"observation": torch.zeros(2, 3, 2, dtype=F64)}, [2, 3]))
    assert outputs["resampled"].all() and particles.batch_size == torch.Size([2, 50])


def test_missing_observations_and_adaptive_resampling_in_the_filter() -> None:
    """A NaN row is a missing observation: zero log-evidence, no reweighting, so (ESS-adaptive)
    no resampling after a resampled step; the outputs stay finite."""
    y = simulate_lgssm(PARAMS, batch_size=3, num_steps=6, generator=torch.Generator().manual_seed(0))[
        "observation"
    ]
    y[:, 2] = math.nan
    outputs, _ = _lgssm_filter(Resampler("ot", ess_threshold=0.5)).filter(
        TensorDict({"observation": y}, [3, 6])
    )
    assert torch.isfinite(outputs["estimate"]).all()
    assert torch.equal(outputs["log_evidence"][:, 2], torch.zeros(3, dtype=F64))
    assert not outputs["resampled"][:, 2].any()


def test_an_ensemble_filter_with_ot_trains() -> None:
    """The NF-DPF with two ensemble members and OT resampling: the ELBO's gradient reaches the
    parameters and is finite; a gradient estimator that needs ancestors is refused at
    construction."""
    from oldpf_td.modules.nfdpf import nf_dpf

    prior = GaussianPrior(torch.zeros(2), torch.eye(2))
    pf = nf_dpf(2, 2, prior, num_particles=10, hidden=(8,), ensemble_size=2, resampler=Resampler("ot", 1.0))
    loss = OnlineELBOLoss(pf, ensemble_size=2)(TensorDict({"observation": torch.randn(4, 3, 2)}, [4, 3]))
    loss["loss_elbo"].backward()
    grads = [p.grad for p in pf.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
    with pytest.raises(ValueError, match="resampling_gradient='stop_gradient' needs ancestor indices"):
        OnlineELBOLoss(pf, resampling_gradient="stop_gradient")


def test_the_config_builds_the_ot_resampler_and_refuses_ancestor_gradients() -> None:
    cfg = FilterConfig(resampler="ot", ot_epsilon=0.3, ot_scaling="diameter", ot_gradient="implicit")
    resampler = Resampler(cfg.resampler, **transport_options(cfg))
    assert resampler.transport == OTOptions(
        epsilon=0.3, tolerance=1e-3, max_iterations=100, scaling="diameter", gradient="implicit"
    )
    for gradient in ("score", "stop_gradient", "marginal"):
        with pytest.raises(ValueError, match=f"filter.resampling_gradient={gradient} needs ancestor"):
            resampling_gradient(FilterConfig(resampler="ot", resampling_gradient=gradient))


# --------------------------------------------------------------------------- against the Kalman filter


def _slow_lgssm() -> LGSSMParams:
    """The 1-D model of the documented bias (``docs/resampling.md``): a persistent state
    (A = 0.9, Q = 0.1) seen through unit noise (C = R = 1), where resampling errors accumulate."""
    one = lambda value: torch.tensor([[value]], dtype=F64)  # noqa: E731
    return LGSSMParams(
        transition=one(0.9),
        transition_cov=one(0.1),
        emission=one(1.0),
        emission_cov=one(1.0),
        initial_mean=torch.zeros(1, dtype=F64),
        initial_cov=one(1.0),
    )


def _per_step_log_likelihood_error(resampler: Resampler, streams: int) -> tuple[float, float]:
    """The bootstrap filter's (N = 100) mean per-step log-likelihood error against the Kalman
    filter's over ``streams`` streams of 50 steps, and its standard error."""
    params = _slow_lgssm()
    y = simulate_lgssm(params, batch_size=streams, num_steps=50, generator=torch.Generator().manual_seed(0))
    observation = y["observation"]
    exact = kalman_filter(params, observation).log_likelihood
    dynamics, measurement, prior = known_linear_gaussian(params)
    pf = build_filter(
        dynamics=dynamics, measurement=measurement, prior=prior, num_particles=100, resampler=resampler
    )
    torch.manual_seed(1)
    with torch.no_grad():
        outputs, _ = pf.filter(TensorDict({"observation": observation}, [streams, 50]))
    error = (outputs["log_evidence"].sum(-1) - exact) / 50
    return error.mean().item(), error.std().item() / streams**0.5


def documented_bias(epsilon: float) -> float:
    """``docs/resampling.md``: the OT bootstrap filter's per-step log-likelihood bias on
    :func:`_slow_lgssm` at N = 100, ``std`` scaling: the systematic filter's -0.002 and about
    ``-0.008 epsilon`` more (measured by ``studies/ot_bias.py``: -0.0052, -0.0110, -0.0237 at
    epsilon = 0.3, 1, 3)."""
    return -0.002 - 0.008 * epsilon


@pytest.mark.parametrize(("epsilon", "streams", "within"), [(3.0, 64, 3.0), (1.0, 32, 4.0)])
def test_the_ot_filter_log_likelihood_is_within_the_documented_bias_of_the_kalman_filter(
    epsilon: float, streams: int, within: float
) -> None:
    """The mean per-step error lies within ``within`` standard errors (measured from the streams)
    of the documented bias. At epsilon = 3 (64 streams, standard error 0.005) the bias, -0.026,
    is three standard errors from the systematic filter's -0.002, so an OT step that did not
    contract the cloud would fail; at epsilon = 1 (32 streams, about 0.004) the check bounds
    the bias from both sides. Deterministic: fixed seeds."""
    mean, standard_error = _per_step_log_likelihood_error(
        Resampler("ot", 1.0, epsilon=epsilon, max_iterations=1000), streams
    )
    assert abs(mean - documented_bias(epsilon)) < within * standard_error, (mean, standard_error)
