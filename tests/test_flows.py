"""Tests of the conditional normalising flows (oldpf_td.modules.flows)."""

from __future__ import annotations

import math
import re

import pytest
import torch
from torch import nn

from oldpf_td.modules.flows import (
    ConditionalAffineCoupling,
    ConditionalElementwiseAffine,
    Flow,
    broadcast_context,
    realnvp,
)

B, N = 3, 7  # streams, particles


@pytest.fixture(autouse=True)
def _seed() -> None:
    torch.manual_seed(1234)


def _perturb(module: nn.Module, scale: float = 0.3) -> nn.Module:
    """Add noise to every parameter, so that no block is close to the identity."""
    with torch.no_grad():
        for p in module.parameters():
            p.add_(scale * torch.randn_like(p))
    return module


def _make(
    kind: str,
    dim: int,
    context_dim: int,
    dtype: torch.dtype = torch.float64,
    ensemble_size: int | None = None,
    parity: int = 0,
) -> nn.Module:
    """A non-trivial flow of the given kind: 'coupling', 'elementwise' or 'flow' (4-block realnvp)."""
    if kind == "coupling":
        module: nn.Module = ConditionalAffineCoupling(
            dim, context_dim, hidden=(16,), parity=parity, ensemble_size=ensemble_size, identity_init=False
        )
    elif kind == "elementwise":
        module = ConditionalElementwiseAffine(
            dim, context_dim, hidden=(16,), ensemble_size=ensemble_size, identity_init=False
        )
    else:
        module = realnvp(
            dim, context_dim, num_blocks=4, hidden=(16, 16), ensemble_size=ensemble_size, identity_init=False
        )
    return _perturb(module).to(dtype)


def _context(context_dim: int, *shape: int, dtype: torch.dtype = torch.float64) -> torch.Tensor | None:
    return torch.randn(*shape, context_dim, dtype=dtype) if context_dim else None


CASES = (
    [("coupling", d, c, p) for d in (2, 3, 5) for c in (0, 3) for p in (0, 1)]
    + [("elementwise", d, c, 0) for d in (1, 2, 3, 5) for c in (0, 3)]
    + [("flow", d, c, 0) for d in (1, 2, 3, 5) for c in (0, 3)]
)


def _case_id(case: tuple) -> str:
    kind, d, c, p = case
    return f"{kind}-d{d}-c{c}-p{p}"


# --------------------------------------------------------------------------- invertibility


@pytest.mark.parametrize("case", CASES, ids=_case_id)
@pytest.mark.parametrize("dtype, tol", [(torch.float32, 1e-5), (torch.float64, 1e-10)], ids=["f32", "f64"])
def test_inverse_of_forward_is_identity(case: tuple, dtype: torch.dtype, tol: float) -> None:
    kind, d, c, parity = case
    flow = _make(kind, d, c, dtype=dtype, parity=parity)
    z = torch.randn(B, N, d, dtype=dtype)
    ctx = _context(c, B, dtype=dtype)
    x, _ = flow(z, ctx)
    assert x.shape == z.shape and x.dtype == dtype
    assert (x - z).abs().max() > 1e-2  # the flow is not trivial
    z2, _ = flow.inverse(x, ctx)
    torch.testing.assert_close(z2, z, atol=tol, rtol=0)
    # and the other way round
    x2, _ = flow(flow.inverse(z, ctx)[0], ctx)
    torch.testing.assert_close(x2, z, atol=tol, rtol=0)


@pytest.mark.parametrize("case", CASES, ids=_case_id)
def test_forward_and_inverse_logdets_cancel(case: tuple) -> None:
    kind, d, c, parity = case
    flow = _make(kind, d, c, parity=parity)
    z = torch.randn(B, N, d, dtype=torch.float64)
    ctx = _context(c, B)
    x, logdet = flow(z, ctx)
    _, inv_logdet = flow.inverse(x, ctx)
    assert logdet.shape == inv_logdet.shape == (B, N)
    assert logdet.abs().max() > 1e-3
    torch.testing.assert_close(
        logdet + inv_logdet, torch.zeros(B, N, dtype=torch.float64), atol=1e-10, rtol=0
    )


# --------------------------------------------------------------------------- log-determinants


@pytest.mark.parametrize("case", CASES, ids=_case_id)
def test_logdet_matches_autograd_jacobian(case: tuple) -> None:
    kind, d, c, parity = case
    flow = _make(kind, d, c, parity=parity)
    z = 1.5 * torch.randn(4, d, dtype=torch.float64)
    ctx = _context(c, 4)
    _, logdet = flow(z, ctx)
    assert logdet.shape == (4,)
    for i in range(z.shape[0]):
        ci = None if ctx is None else ctx[i : i + 1]

        def f(v: torch.Tensor, ci: torch.Tensor | None = ci) -> torch.Tensor:
            return flow(v.unsqueeze(0), ci)[0].squeeze(0)

        jac = torch.autograd.functional.jacobian(f, z[i])
        expected = torch.linalg.slogdet(jac).logabsdet
        torch.testing.assert_close(logdet[i], expected, atol=1e-10, rtol=1e-10)
        # the inverse log-det at x is minus the forward log-det at z
        x = f(z[i])
        _, inv = flow.inverse(x.unsqueeze(0), ci)
        torch.testing.assert_close(inv[0], -expected, atol=1e-10, rtol=1e-10)


def test_coupling_keeps_the_conditioning_half_fixed() -> None:
    z = torch.randn(B, N, 5, dtype=torch.float64)
    for parity, fixed, moved in ((0, [0, 1, 2], [3, 4]), (1, [3, 4], [0, 1, 2])):
        block = _make("coupling", 5, 0, parity=parity)
        x, _ = block(z)
        assert torch.equal(x[..., fixed], z[..., fixed])
        assert (x[..., moved] - z[..., moved]).abs().min() > 0


# --------------------------------------------------------------------------- context broadcasting


@pytest.mark.parametrize(
    "kind, d", [("coupling", 5), ("elementwise", 1), ("elementwise", 3), ("flow", 5), ("flow", 1)]
)
def test_context_broadcast_equals_expanded_context(kind: str, d: int) -> None:
    flow = _make(kind, d, 3)
    z = torch.randn(B, N, d, dtype=torch.float64)
    ctx = torch.randn(B, 3, dtype=torch.float64)
    expanded = ctx.unsqueeze(1).expand(B, N, 3).contiguous()
    x1, ld1 = flow(z, ctx)
    x2, ld2 = flow(z, expanded)
    torch.testing.assert_close(x1, x2, atol=1e-12, rtol=0)
    torch.testing.assert_close(ld1, ld2, atol=1e-12, rtol=0)
    z1, il1 = flow.inverse(x1, ctx)
    z2, il2 = flow.inverse(x1, expanded)
    torch.testing.assert_close(z1, z2, atol=1e-12, rtol=0)
    torch.testing.assert_close(il1, il2, atol=1e-12, rtol=0)
    # a different context per stream changes the result
    x3, _ = flow(z, ctx.flip(0))
    assert (x3 - x1).abs().max() > 1e-3


def test_broadcast_context_shapes() -> None:
    like = torch.zeros(B, N, 5)
    assert broadcast_context(None, like) is None
    same = torch.randn(B, N, 2)
    assert broadcast_context(same, like) is same
    out = broadcast_context(torch.randn(B, 2), like)
    assert out is not None and out.shape == (B, N, 2)
    out = broadcast_context(torch.randn(2), torch.zeros(N, 5))
    assert out is not None and out.shape == (N, 2)
    for bad in (
        torch.randn(B + 1, 2),
        torch.randn(N, 2),
        torch.randn(B, N + 1, 2),
        torch.randn(2),
        torch.tensor(1.0),
    ):
        with pytest.raises(ValueError, match=r"\(3, 7, 5\)") as info:
            broadcast_context(bad, like)
        assert str(tuple(bad.shape)) in str(info.value)


@pytest.mark.parametrize("kind, d", [("coupling", 5), ("elementwise", 2), ("flow", 1)])
def test_bad_context_batch_shape_raises(kind: str, d: int) -> None:
    flow = _make(kind, d, 3)
    z = torch.randn(B, N, d, dtype=torch.float64)
    for bad in ((B + 1, 3), (N, 3), (B, N + 1, 3)):
        with pytest.raises(ValueError, match=re.escape(str(bad))):
            flow(z, torch.randn(*bad, dtype=torch.float64))
        with pytest.raises(ValueError, match=re.escape(str(bad))):
            flow.inverse(z, torch.randn(*bad, dtype=torch.float64))


# --------------------------------------------------------------------------- bounded scale


@pytest.mark.parametrize(
    "kind, d, c", [("coupling", 2, 0), ("coupling", 5, 3), ("elementwise", 1, 0), ("elementwise", 3, 2)]
)
def test_huge_weights_keep_outputs_finite_and_logdet_bounded(kind: str, d: int, c: int) -> None:
    bound = 2.0
    if kind == "coupling":
        block: nn.Module = ConditionalAffineCoupling(
            d, c, hidden=(8,), log_scale_bound=bound, identity_init=False
        )
    else:
        block = ConditionalElementwiseAffine(d, c, hidden=(8,), log_scale_bound=bound, identity_init=False)
    with torch.no_grad():
        for p in block.parameters():
            p.copy_(1e4 * torch.sign(torch.randn_like(p)))
    z = 10 * torch.randn(B, N, d)
    ctx = _context(c, B, dtype=torch.float32)
    x, logdet = block(z, ctx)
    zi, inv_logdet = block.inverse(z, ctx)
    for t in (x, logdet, zi, inv_logdet):
        assert torch.isfinite(t).all()
    assert logdet.abs().max() <= d * bound + 1e-4
    assert inv_logdet.abs().max() <= d * bound + 1e-4
    assert logdet.abs().max() > 0.5 * bound  # the bound is reached, not a trivial zero


def test_flow_logdet_bounded_per_block() -> None:
    flow = realnvp(4, 2, num_blocks=3, hidden=(8,), log_scale_bound=1.5, identity_init=False)
    with torch.no_grad():
        for p in flow.parameters():
            p.mul_(1e5)
    x, logdet = flow(torch.randn(B, N, 4), torch.randn(B, 2))
    assert torch.isfinite(x).all() and torch.isfinite(logdet).all()
    assert logdet.abs().max() <= 3 * 4 * 1.5 + 1e-4


# --------------------------------------------------------------------------- identity initialisation


@pytest.mark.parametrize("d", [1, 2, 5])
@pytest.mark.parametrize("c", [0, 3])
def test_identity_init_is_exactly_the_identity(d: int, c: int) -> None:
    blocks: list[nn.Module] = [realnvp(d, c, num_blocks=3), ConditionalElementwiseAffine(d, c)]
    if d >= 2:
        blocks += [ConditionalAffineCoupling(d, c, parity=1), realnvp(d, c, num_blocks=2, ensemble_size=3)]
    z = torch.randn(B, N, d)
    ctx = _context(c, B, dtype=torch.float32)
    for flow in blocks:
        x, logdet = flow(z, ctx)
        assert torch.equal(x, z)
        assert torch.equal(logdet, torch.zeros(B, N))
        zi, inv_logdet = flow.inverse(z, ctx)
        assert torch.equal(zi, z)
        assert torch.equal(inv_logdet, torch.zeros(B, N))


def test_empty_flow_is_identity() -> None:
    flow = Flow([])
    z = torch.randn(B, N, 4)
    x, logdet = flow(z)
    assert torch.equal(x, z) and logdet.shape == (B, N) and not logdet.any()
    zi, inv_logdet = flow.inverse(z)
    assert torch.equal(zi, z) and inv_logdet.shape == (B, N) and not inv_logdet.any()
    assert len(realnvp(3, num_blocks=0).blocks) == 0


def test_realnvp_structure() -> None:
    flow = realnvp(5, 2, num_blocks=4)
    assert [type(b) for b in flow.blocks] == [ConditionalAffineCoupling] * 4
    assert [b.parity for b in flow.blocks] == [0, 1, 0, 1]
    flow1 = realnvp(1, 2, num_blocks=3)
    assert [type(b) for b in flow1.blocks] == [ConditionalElementwiseAffine] * 3


# --------------------------------------------------------------------------- ensembles


def _copy_member(ensemble: nn.Module, single: nn.Module, k: int) -> None:
    ens_params = dict(ensemble.named_parameters())
    single_params = dict(single.named_parameters())
    assert ens_params.keys() == single_params.keys()
    with torch.no_grad():
        for name, p in single_params.items():
            assert ens_params[name].shape == (2, *p.shape)
            p.copy_(ens_params[name][k])


@pytest.mark.parametrize(
    "kind, d, c",
    [
        ("coupling", 5, 3),
        ("coupling", 2, 0),
        ("elementwise", 3, 0),
        ("elementwise", 1, 2),
        ("flow", 5, 3),
        ("flow", 1, 0),
        ("flow", 1, 2),
    ],
)
def test_ensemble_equals_separate_members(kind: str, d: int, c: int) -> None:
    ensemble = _make(kind, d, c, ensemble_size=2, parity=1)
    singles = [_make(kind, d, c, parity=1) for _ in range(2)]
    for k, single in enumerate(singles):
        _copy_member(ensemble, single, k)
    z = torch.randn(4, N, d, dtype=torch.float64)
    ctx = _context(c, 4)
    x, logdet = ensemble(z, ctx)
    zi, inv_logdet = ensemble.inverse(z, ctx)
    for k, single in enumerate(singles):
        rows = slice(2 * k, 2 * k + 2)
        ck = None if ctx is None else ctx[rows]
        xk, ldk = single(z[rows], ck)
        torch.testing.assert_close(x[rows], xk, atol=1e-12, rtol=0)
        torch.testing.assert_close(logdet[rows], ldk, atol=1e-12, rtol=0)
        zk, ilk = single.inverse(z[rows], ck)
        torch.testing.assert_close(zi[rows], zk, atol=1e-12, rtol=0)
        torch.testing.assert_close(inv_logdet[rows], ilk, atol=1e-12, rtol=0)
    # the members really differ
    x_swapped, _ = singles[1](z[:2], None if ctx is None else ctx[:2])
    assert (x_swapped - x[:2]).abs().max() > 1e-3


def test_ensemble_rejects_bad_batch() -> None:
    flow = realnvp(3, 0, ensemble_size=2, identity_init=False)
    with pytest.raises(ValueError, match="multiple"):
        flow(torch.randn(3, N, 3))
    with pytest.raises(ValueError, match=r"\(3,\)"):
        flow(torch.randn(3))
    elementwise = ConditionalElementwiseAffine(3, ensemble_size=2)
    with pytest.raises(ValueError, match="multiple"):
        elementwise(torch.randn(3, N, 3))


# --------------------------------------------------------------------------- bad input


@pytest.mark.parametrize("kind, d", [("coupling", 4), ("elementwise", 1), ("flow", 4)])
def test_bad_inputs_raise_with_shapes(kind: str, d: int) -> None:
    with_ctx = _make(kind, d, 3)
    no_ctx = _make(kind, d, 0)
    z = torch.randn(2, N, d, dtype=torch.float64)
    wrong = torch.randn(2, N, d + 1, dtype=torch.float64)
    ctx = torch.randn(2, 3, dtype=torch.float64)
    for method in ("forward", "inverse"):
        with pytest.raises(ValueError, match=rf"\(\*batch, {d}\).*\(2, 7, {d + 1}\)"):
            getattr(with_ctx, method)(wrong, ctx)
        with pytest.raises(ValueError, match=rf"\(\*batch, {d}\).*\(2, 7, {d + 1}\)"):
            getattr(no_ctx, method)(wrong)
        with pytest.raises(ValueError, match=r"\(\*batch, 3\).*None"):
            getattr(with_ctx, method)(z)
        with pytest.raises(ValueError, match=r"\(2, 3\).*context_dim is 0"):
            getattr(no_ctx, method)(z, ctx)
        with pytest.raises(ValueError, match=r"\(\*batch, 3\).*\(2, 4\)"):
            getattr(with_ctx, method)(z, torch.randn(2, 4, dtype=torch.float64))


def test_coupling_needs_two_dims() -> None:
    with pytest.raises(ValueError, match="ConditionalElementwiseAffine"):
        ConditionalAffineCoupling(1)
    with pytest.raises(ValueError, match="parity"):
        ConditionalAffineCoupling(3, parity=2)
    with pytest.raises(ValueError, match="log_scale_bound"):
        ConditionalElementwiseAffine(3, log_scale_bound=0.0)


# --------------------------------------------------------------------------- gradients


def test_gradients_reach_parameters_and_context() -> None:
    flow = realnvp(5, 3, num_blocks=2, identity_init=True)
    z = torch.randn(B, N, 5)
    ctx = torch.randn(B, 3, requires_grad=True)
    x, logdet = flow(z, ctx)
    (x.square().sum() + logdet.sum()).backward()
    # at the identity only the last layers get gradients
    assert all(
        b.net[-1].weight.grad is not None and b.net[-1].weight.grad.abs().sum() > 0 for b in flow.blocks
    )
    _perturb(flow)
    flow.zero_grad()
    x, logdet = flow(z, ctx)
    (x.square().sum() + logdet.sum()).backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in flow.parameters())
    assert ctx.grad is not None and ctx.grad.abs().sum() > 0
    assert math.isfinite(float(logdet.detach().sum()))
