"""The hand-written MLP passes (``oldpf_td.modules.mlp_kernels``) against autograd and float64.

The ``fast`` kernels sum the products in another order and compute ``tanh`` through a
sigmoid, so they equal the layer-by-layer ``reference`` modules to float tolerance, not to
the bit. The MLP tests lower ``MIN_ROWS`` so that inputs of a few rows take the fast path
(one test checks the threshold itself).

Tolerances: float32 rounding of sums over at most 32 terms of size one is below about
1e-5 absolute (about 32 ulps of the largest term); ``torch.autograd.gradcheck`` in float64
checks the hand-written backward to its default 1e-5 / 1e-3 against finite differences.
"""

from __future__ import annotations

import itertools

import pytest
import torch
from torch import nn

from oldpf_td.modules import nets
from oldpf_td.modules.flows import realnvp
from oldpf_td.modules.mlp_kernels import (
    network_kernels,
    set_network_kernels,
    tanh_mlp,
    uses_fast_kernels,
)
from oldpf_td.modules.nets import MLP

F64 = torch.float64


@pytest.fixture(autouse=True)
def fast_from_one_row(monkeypatch: pytest.MonkeyPatch) -> None:
    """Let the fast kernels take inputs of any size (``MIN_ROWS`` keeps small ones layer by layer)."""
    monkeypatch.setattr(nets, "MIN_ROWS", 1)


def _randomised(module: nn.Module, seed: int, dtype: torch.dtype = torch.float32) -> nn.Module:
    """``module`` in ``dtype`` with every parameter drawn from N(0, 0.5^2) (zero layers act)."""
    gen = torch.Generator().manual_seed(seed)
    module = module.to(dtype)
    with torch.no_grad():
        for p in module.parameters():
            p.copy_(0.5 * torch.randn(p.shape, generator=gen))  # float32 draws, whatever the dtype
    return module


def _outputs_and_grads(mlp: MLP, inputs: list[torch.Tensor], context: bool, kernels: str):
    with network_kernels(kernels):
        out = mlp.forward_with_context(*inputs) if context else mlp(inputs[0])
        weight = torch.linspace(-1.0, 1.0, out.numel(), dtype=out.dtype).reshape(out.shape)
        grads = torch.autograd.grad((out * weight).sum(), [*inputs, *mlp.parameters()])
    return out, grads


@pytest.mark.parametrize("ensemble", [None, 3])
@pytest.mark.parametrize("hidden", [(32,), (16, 8)])
@pytest.mark.parametrize("context", [False, True])
def test_fast_kernels_match_float64_layers(
    ensemble: int | None, hidden: tuple[int, ...], context: bool
) -> None:
    """Outputs and every gradient of the fast kernels within float32 rounding of the float64 layers."""
    mlp = _randomised(MLP(8, 4, hidden=hidden, ensemble_size=ensemble), seed=1)
    gen = torch.Generator().manual_seed(2)
    if context:
        inputs = [torch.randn(6, 7, 5, generator=gen), torch.randn(6, 3, generator=gen)]
    else:
        inputs = [torch.randn(6, 7, 8, generator=gen)]
    inputs = [x.requires_grad_() for x in inputs]
    out, grads = _outputs_and_grads(mlp, inputs, context, "fast")
    exact = _randomised(MLP(8, 4, hidden=hidden, ensemble_size=ensemble), seed=1, dtype=F64)
    exact_inputs = [x.detach().double().requires_grad_() for x in inputs]
    exact_out, exact_grads = _outputs_and_grads(exact, exact_inputs, context, "reference")
    torch.testing.assert_close(out.double(), exact_out, rtol=0, atol=1e-5)
    for grad, exact_grad in zip(grads, exact_grads, strict=True):
        scale = exact_grad.abs().max().item()
        torch.testing.assert_close(grad.double(), exact_grad, rtol=0, atol=1e-5 * max(scale, 1.0))


@pytest.mark.parametrize("groups", [1, 3])
@pytest.mark.parametrize("hidden", [(5,), (5, 4)])
def test_tanh_mlp_backward_against_finite_differences(groups: int, hidden: tuple[int, ...]) -> None:
    """The hand-written backward of two- and three-layer MLPs, every input, by gradcheck in float64."""
    gen = torch.Generator().manual_seed(3)
    widths = [3, *hidden, 2]
    x = torch.randn(2, 6, 3, generator=gen, dtype=F64)
    shift = torch.randn(2, groups, widths[1], generator=gen, dtype=F64)
    weights = [torch.randn(2, o, i, generator=gen, dtype=F64) for i, o in itertools.pairwise(widths)]
    biases = [torch.randn(2, o, generator=gen, dtype=F64) for o in widths[2:]]
    params = [t.requires_grad_() for t in (x, shift, *weights, *biases)]
    layers = len(weights)

    def run(*p: torch.Tensor) -> torch.Tensor:
        return tanh_mlp(p[0], p[1], list(p[2 : 2 + layers]), list(p[2 + layers :]))

    assert torch.autograd.gradcheck(run, params)


def test_tanh_mlp_is_the_tanh_network() -> None:
    """``tanh_mlp`` against the network written out in float64 with ``torch.tanh``."""
    gen = torch.Generator().manual_seed(4)
    x = torch.randn(2, 6, 3, generator=gen, dtype=F64)
    shift = torch.randn(2, 2, 5, generator=gen, dtype=F64)
    w0, w1, w2 = (torch.randn(2, o, i, generator=gen, dtype=F64) for o, i in [(5, 3), (4, 5), (2, 4)])
    b1, b2 = torch.randn(2, 4, generator=gen, dtype=F64), torch.randn(2, 2, generator=gen, dtype=F64)
    pre = (x @ w0.mT).reshape(2, 2, 3, 5) + shift.unsqueeze(2)
    h = torch.tanh(torch.tanh(pre.reshape(2, 6, 5)) @ w1.mT + b1.unsqueeze(1))
    expected = h @ w2.mT + b2.unsqueeze(1)
    torch.testing.assert_close(tanh_mlp(x, shift, [w0, w1, w2], [b1, b2]), expected, rtol=1e-12, atol=1e-12)


def test_flow_round_trip_and_gradients_under_both_kernels() -> None:
    """A conditional RealNVP flow: inverse(forward(z)) = z, and the two kernels' gradients agree."""
    flow = _randomised(realnvp(5, context_dim=3, num_blocks=2, ensemble_size=2), seed=5)
    gen = torch.Generator().manual_seed(6)
    z, c = torch.randn(4, 50, 5, generator=gen), torch.randn(4, 3, generator=gen)
    results = {}
    for kernels in ("fast", "reference"):
        with network_kernels(kernels):
            x, log_det = flow(z, c)
            back, inverse_log_det = flow.inverse(x, c)
            torch.testing.assert_close(back, z, rtol=0, atol=1e-4)
            torch.testing.assert_close(inverse_log_det, -log_det, rtol=0, atol=1e-4)
            grads = torch.autograd.grad(x.square().sum() + log_det.sum(), list(flow.parameters()))
        results[kernels] = (x, grads)
    torch.testing.assert_close(results["fast"][0], results["reference"][0], rtol=0, atol=1e-4)
    for fast, reference in zip(results["fast"][1], results["reference"][1], strict=True):
        scale = reference.abs().max().item()
        torch.testing.assert_close(fast, reference, rtol=0, atol=1e-4 * max(scale, 1.0))


def test_reference_kernels_are_the_layers_to_the_bit() -> None:
    """Under ``reference`` the MLP is ``nn.Sequential``'s layer-by-layer composition, bit for bit."""
    mlp = _randomised(MLP(4, 3, hidden=(32,), ensemble_size=2), seed=7)
    x = torch.randn(4, 9, 4, generator=torch.Generator().manual_seed(8))
    with network_kernels("reference"):
        assert torch.equal(mlp(x), nn.Sequential.forward(mlp, x))


def test_hooked_layer_runs_layer_by_layer() -> None:
    """A forward hook on a layer is honoured: the fast kernels step aside for that MLP."""
    mlp = _randomised(MLP(4, 3, hidden=(8,), ensemble_size=2), seed=9)
    seen = []
    mlp[1].register_forward_hook(lambda module, args, out: seen.append(out.shape))
    with network_kernels("fast"):
        mlp(torch.randn(4, 5, 4))
    assert seen == [torch.Size([4, 5, 8])]


def test_kernel_choice_is_named_and_restored() -> None:
    assert not uses_fast_kernels()  # the default: the committed results' arithmetic
    with pytest.raises(ValueError, match="'fastest'"):
        set_network_kernels("fastest")
    with network_kernels("fast"):
        assert uses_fast_kernels()
    assert not uses_fast_kernels()


def test_small_inputs_run_layer_by_layer(monkeypatch: pytest.MonkeyPatch) -> None:
    """Below ``MIN_ROWS`` rows the fast choice runs the layers (bit-equal); from it on, ``tanh_mlp``."""
    monkeypatch.setattr(nets, "MIN_ROWS", 64)
    calls = []
    monkeypatch.setattr(nets, "tanh_mlp", lambda *args: calls.append(args) or tanh_mlp(*args))
    mlp = _randomised(MLP(4, 3, hidden=(32,), ensemble_size=2), seed=10)
    small, large = torch.randn(2, 31, 4), torch.randn(2, 32, 4)
    with network_kernels("fast"):
        small_out = mlp(small)
        assert not calls
        mlp(large)
        assert len(calls) == 1
    assert torch.equal(small_out, nn.Sequential.forward(mlp, small))


def test_bad_shift_is_refused_by_shape() -> None:
    x, shift = torch.randn(2, 6, 3), torch.randn(2, 4, 5)
    with pytest.raises(ValueError, match=r"shift of shape \(2, 4, 5\)"):
        tanh_mlp(x, shift, [torch.randn(2, 5, 3), torch.randn(2, 2, 5)], [torch.randn(2, 2)])


def test_second_derivatives_are_refused_not_wrong() -> None:
    """The hand-written backward is not itself differentiable: a double backward raises."""
    mlp = _randomised(MLP(4, 3, hidden=(8,), ensemble_size=2), seed=11)
    x = torch.randn(4, 5, 4, requires_grad=True)
    with network_kernels("fast"):
        (grad,) = torch.autograd.grad(mlp(x).square().sum(), [x], create_graph=True)
    with pytest.raises(RuntimeError, match="once_differentiable"):
        grad.sum().backward()
