"""The library's NF-DPF step against a hand-written plain-torch floor, timed in the same rounds.

    python benchmarks/nfdpf_floor.py [--threads 1] [--streams 1 64] [--steps 100] [--rounds 9]
                                      [--compile [--unroll 10]]

The filter is ``nf_dpf(5, 5, GaussianPrior(...), num_particles=100, hidden=(32,), num_blocks=2,
resampler="multinomial")`` on the paper's pre-training LGSSM at d = 5 (``lgssm_params(5,
stage="pretrain", variant="paper")``: ``x_0 ~ N(0, I)``, ``C = 0.5 I``), float32: a flow
dynamics (a residual-MLP mean, a diagonal Gaussian, two RealNVP couplings), a conditional flow
proposal (its base mean and its two couplings conditioned on ``y_t``) and a flow measurement (a
linear mean, an elementwise affine block and two couplings conditioned on ``x_t``), resampled
at every step. The flows start as the identity (zero last layers), so every parameter is first
moved by a seeded ``N(0, 0.02^2)`` draw: the flows then really act, as after training (larger
moves, or the online stage's ``C = 10 I`` observations, send the untrained filter's states off to
1e12 within 100 steps).

The floor is the same filter at every step -- propose from the conditional flow, the dynamics'
transition density through its inverse flow, the measurement's likelihood through its inverse
flow, weigh, log-evidence, weighted-mean estimate, multinomial resampling -- written as plain
tensor operations on the library filter's own parameter tensors (read from its modules once; no
module call, no TensorDict, no check inside the loop). Shared parameters: forward+backward
differentiates the summed log-evidence of both with respect to the same tensors (all of the
filter's parameters). The library runs its fused step (the default) with all its per-step
outputs and, in the same rounds, with the log-evidence alone (``--compile`` adds the fused step
through ``torch.compile``, ``compile_step=True``, all outputs; ``--unroll K`` that with ``K`` steps
a compiled call, ``compile_unroll=K``). The implementations alternate
within each round and the figure is the median over rounds (the timing loop:
``floor_speed.print_table``); the ratio is the one to read.

The floor times its resampling with ``torch.multinomial``, which draws other random numbers than
the library's CDF inversion. So the check at start runs the floor once with the library's draw
instead (uniforms ``torch.rand(B, N)`` against the normalised cumulative weights) from the same
seed -- the same random numbers in the same order (prior, then per step the proposal's normal
draw and the resampling's uniforms) -- over one window (B = 4, 30 steps), and asserts that the
per-step log-evidence, the estimates and the gradient of the summed log-evidence with respect to
every parameter equal the library's to float32 tolerance. Only the resampling call differs
between the checked and the timed floor.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable

import torch
from floor_speed import add_unroll_argument, print_table
from tensordict import TensorDict
from torch.nn.functional import linear

from oldpf_td import lgssm_params, simulate_lgssm
from oldpf_td.modules.nfdpf import nf_dpf
from oldpf_td.modules.priors import GaussianPrior

N_PARTICLES = 100
DIM = 5
LOG_2PI = math.log(2 * math.pi)
#: The paper's pre-training LGSSM: observations of order one, which the untrained networks follow.
STAGE = {"stage": "pretrain", "variant": "paper"}
#: The standard deviation of the seeded move of every parameter.
PERTURBATION = 0.02


def _library(outputs: tuple[str, ...] | None = None, seed: int = 0):
    """The library's NF-DPF (fused step), its parameters moved by a seeded small draw; ``outputs``:
    the per-step outputs it records (``None``: all)."""
    params = lgssm_params(DIM, **STAGE)
    prior = GaussianPrior(params.initial_mean, params.initial_cov)
    pf = nf_dpf(
        DIM,
        params.obs_dim,
        prior,
        num_particles=N_PARTICLES,
        hidden=(32,),
        num_blocks=2,
        resampler="multinomial",
        ess_threshold=1.0,  # every step: the committed figures' setting
    )
    pf.outputs = outputs  # nf_dpf takes no outputs; the filter's attribute (see ParticleFilter)
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for parameter in pf.parameters():
            parameter.add_(PERTURBATION * torch.randn(parameter.shape, generator=generator))
    return pf


def _library_run(pf) -> tuple[Callable[[torch.Tensor], torch.Tensor], list[torch.Tensor]]:
    def run(y: torch.Tensor) -> torch.Tensor:
        outputs, _ = pf.filter(TensorDict({"observation": y}, batch_size=y.shape[:2]))
        return outputs["log_evidence"]

    return run, list(pf.parameters())


def _mlp(net) -> tuple[torch.Tensor, ...]:
    """``(W1, b1, W2, b2)`` of a one-hidden-layer MLP."""
    return net[0].weight, net[0].bias, net[2].weight, net[2].bias


def _coupling(block) -> tuple:
    """A coupling's MLP tensors, its split and its log-scale bound."""
    return (*_mlp(block.net), block.parity, block._halves, block.log_scale_bound)


def _log_scale(noise) -> torch.Tensor:
    return noise.lo + (noise.hi - noise.lo) * torch.sigmoid(noise.raw)


def _couple(x: torch.Tensor, blocks, context: torch.Tensor | None, inverse: bool):
    """RealNVP couplings on ``x`` ``(B, N, d)``: ``(x', log|det|)``. The context is ``None``,
    ``(B, c)`` (one per stream: its share of the first layer once per stream) or ``(B, N, c)``."""
    lower, upper, log_det = None, None, None
    for w1, b1, w2, b2, parity, halves, bound in reversed(blocks) if inverse else blocks:
        if lower is None:
            lower, upper = x.split_with_sizes(halves, dim=-1)
        fixed, trans = (lower, upper) if parity == 0 else (upper, lower)
        k = fixed.shape[-1]
        if context is None:
            hidden = linear(fixed, w1, b1)
        elif context.dim() == fixed.dim():
            hidden = linear(torch.cat((fixed, context), -1), w1, b1)
        else:
            hidden = linear(fixed, w1[:, :k]) + linear(context, w1[:, k:], b1).unsqueeze(-2)
        raw, shift = (linear(torch.tanh(hidden), w2) + b2).split_with_sizes(2 * (trans.shape[-1],), -1)
        s = torch.tanh(raw * (1.0 / bound)) * (-bound if inverse else bound)
        trans = (trans - shift) * torch.exp(s) if inverse else torch.addcmul(shift, trans, torch.exp(s))
        lower, upper = (fixed, trans) if parity == 0 else (trans, fixed)
        log_det = s.sum(-1) if log_det is None else log_det + s.sum(-1)
    return torch.cat((lower, upper), -1), log_det


def _multinomial(weights: torch.Tensor) -> torch.Tensor:
    return torch.multinomial(weights.detach(), weights.shape[-1], replacement=True)


def _inverse_cdf(weights: torch.Tensor) -> torch.Tensor:
    """The library's multinomial draw (the same uniforms): for the equivalence check."""
    cdf = torch.cumsum(weights.detach(), -1)
    cdf = cdf / cdf[..., -1:]
    index = torch.searchsorted(cdf, torch.rand(weights.shape), right=True)
    return index.clamp_(max=weights.shape[-1] - 1)


def _floor(pf, resample: Callable[[torch.Tensor], torch.Tensor] = _multinomial):
    """The NF-DPF in plain torch on ``pf``'s parameter tensors: ``run(y) -> (log_evidence (B, T),
    estimates (B, T, d))``."""
    modules = pf.step.module
    proposal, dynamics = modules["propose"].proposal, modules["propose"].dynamics
    measurement = modules["likelihood"].measurement
    prior_mean, prior_factor = pf.prior.mean, pf.prior.scale_tril
    d_mean = (dynamics.mean_map.linear.layer.weight, dynamics.mean_map.linear.layer.bias)
    d_mlp = _mlp(dynamics.mean_map.correction)
    d_flow = [_coupling(block) for block in dynamics.flow.blocks]
    q_mean = (proposal.base_mean.linear.layer.weight, proposal.base_mean.linear.layer.bias)
    q_mlp = _mlp(proposal.base_mean.correction)
    q_flow = [_coupling(block) for block in proposal.flow.blocks]
    affine, *m_couplings = measurement.flow.blocks
    a_mlp, a_bound = _mlp(affine.net), affine.log_scale_bound
    m_flow = [_coupling(block) for block in m_couplings]
    m_mean = (measurement.mean_map.layer.weight, measurement.mean_map.layer.bias)

    def run(y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        batch, steps, _ = y.shape
        n = N_PARTICLES
        # Per-window constants: the noise scales and the proposal's weights split into x and y parts.
        d_log_scale, q_log_scale = _log_scale(dynamics.noise), _log_scale(proposal.noise)
        d_inverse_scale, d_log_norm = torch.exp(-d_log_scale), d_log_scale.sum() + 0.5 * DIM * LOG_2PI
        q_scale, q_log_norm = torch.exp(q_log_scale), q_log_scale.sum() + 0.5 * DIM * LOG_2PI
        qw, qb = q_mean
        qw1, qb1, qw2, qb2 = q_mlp
        qw_x, qw_y, qw1_x, qw1_y = qw[:, :DIM], qw[:, DIM:], qw1[:, :DIM], qw1[:, DIM:]
        dw, db = d_mean
        dw1, db1, dw2, db2 = d_mlp
        aw1, ab1, aw2, ab2 = a_mlp
        x = prior_mean + torch.randn(batch, n, DIM) @ prior_factor.T
        uniform = torch.full((batch, n), -math.log(n))
        log_weight = uniform
        evidence, estimates = [], []
        for t in range(steps):
            y_t = y[:, t]
            # Proposal: base mean of [x_{t-1}, y_t], Gaussian draw, flow conditioned on y_t.
            hidden = torch.tanh(linear(x, qw1_x) + linear(y_t, qw1_y, qb1).unsqueeze(-2))
            mean = linear(x, qw_x) + linear(y_t, qw_y, qb).unsqueeze(-2) + (linear(hidden, qw2) + qb2)
            eps = torch.randn_like(mean)
            new, log_det = _couple(mean + eps * q_scale, q_flow, y_t, inverse=False)
            log_q = -0.5 * eps.square().sum(-1) - q_log_norm - log_det
            # Transition density: the dynamics' flow inverted, the Gaussian around its mean.
            base, log_det = _couple(new, d_flow, None, inverse=True)
            mean = linear(x, dw) + db + (linear(torch.tanh(linear(x, dw1, db1)), dw2) + db2)
            z = (base - mean) * d_inverse_scale
            log_p = -0.5 * z.square().sum(-1) - d_log_norm + log_det
            # Likelihood: y_t minus the linear mean, the conditional flow inverted given x_t.
            residual = y_t.unsqueeze(1) - (linear(new, m_mean[0]) + m_mean[1])
            u, log_det = _couple(residual, m_flow, new, inverse=True)
            out = linear(torch.tanh(linear(new, aw1, ab1)), aw2) + ab2
            raw, shift = out.split_with_sizes((DIM, DIM), -1)
            neg_s = torch.tanh(raw * (1.0 / a_bound)) * -a_bound
            u = (u - shift) * torch.exp(neg_s)
            log_l = -0.5 * (u.square().sum(-1) + DIM * LOG_2PI) + (log_det + neg_s.sum(-1))
            # Weigh, log-evidence (the previous weights are uniform), estimate, resample.
            log_weight = log_weight + (log_l + log_p - log_q)
            total = torch.logsumexp(log_weight, -1, keepdim=True)
            log_weight = log_weight - total
            evidence.append(total.squeeze(-1))
            weights = log_weight.exp()
            estimates.append((weights.unsqueeze(-2) @ new).squeeze(-2))
            index = resample(weights)
            x = new.gather(1, index.unsqueeze(-1).expand(-1, -1, DIM))
            log_weight = uniform
        return torch.stack(evidence, 1), torch.stack(estimates, 1)

    return run


def check_equivalence(pf, y: torch.Tensor, seed: int = 1) -> dict[str, float]:
    """Largest differences between the library and the floor with its draws, one window."""
    floor = _floor(pf, resample=_inverse_cdf)
    parameters = list(pf.parameters())
    torch.manual_seed(seed)
    outputs, _ = pf.filter(TensorDict({"observation": y}, batch_size=y.shape[:2]))
    library_grads = torch.autograd.grad(outputs["log_evidence"].sum(), parameters)
    torch.manual_seed(seed)
    evidence, estimates = floor(y)
    floor_grads = torch.autograd.grad(evidence.sum(), parameters)
    torch.testing.assert_close(evidence, outputs["log_evidence"], rtol=1e-5, atol=1e-3)
    torch.testing.assert_close(estimates, outputs["estimate"], rtol=1e-5, atol=1e-4)
    for a, b in zip(floor_grads, library_grads, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-3, atol=1e-3 * b.abs().max().item())
    relative = max(
        ((a - b).abs().max() / b.abs().max().clamp_min(1e-30)).item()
        for a, b in zip(floor_grads, library_grads, strict=True)
    )
    return {
        "log-evidence": (evidence - outputs["log_evidence"]).abs().max().item(),
        "log-evidence scale": outputs["log_evidence"].abs().max().item(),
        "estimate": (estimates - outputs["estimate"]).abs().max().item(),
        "gradient (relative to each parameter's largest)": relative,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--streams", type=int, nargs="+", default=[1, 64])
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--rounds", type=int, default=9)
    parser.add_argument(
        "--compile", action="store_true", help="also time the fused step through torch.compile"
    )
    add_unroll_argument(parser)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    params = lgssm_params(DIM, **STAGE)
    torch.manual_seed(0)  # the networks' initial weights
    pf = _library()
    check_y = simulate_lgssm(params, 4, 30, generator=torch.Generator().manual_seed(1))["observation"]
    differences = check_equivalence(pf, check_y)
    print("equivalence (B = 4, T = 30, the same draws), largest differences:")
    for name, value in differences.items():
        print(f"  {name}: {value:.3g}")
    floor_run = _floor(pf)
    evidence_only = _library(outputs=("log_evidence",))
    evidence_only.load_state_dict(pf.state_dict())
    implementations = {
        "floor": (lambda y: floor_run(y)[0], list(pf.parameters())),
        "fused step": _library_run(pf),
        "fused, log-evidence only": _library_run(evidence_only),
    }
    if args.compile:
        for unroll in (1, *args.unroll):
            compiled = _library()
            compiled.load_state_dict(pf.state_dict())
            compiled.compile_step, compiled.compile_unroll = True, unroll
            name = "fused, compiled" + (f", {unroll} steps a call" if unroll > 1 else "")
            implementations[name] = _library_run(compiled)
    print(
        f"threads {torch.get_num_threads()}; d = {DIM}, N = {N_PARTICLES}, T = {args.steps}, float32; "
        "ms per step, median of rounds"
    )
    print_table(implementations, params, args.streams, args.steps, args.rounds)


if __name__ == "__main__":
    main()
