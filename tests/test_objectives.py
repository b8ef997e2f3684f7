"""Tests of the objectives (oldpf_td.objectives): the online ELBO and the supervised loss.

The ELBO is checked against a brute-force computation of the paper's Eq. (loss),

    L = - sum_t log( sum_i w_t^i / sum_j w~_{t-1}^j ),

on tiny cases (B=2, N=3, L=4) in float64:

- a bootstrap filter on a known linear Gaussian model, re-implemented by hand with
  plain tensors and the same sequence of torch RNG calls (prior draw, one process
  noise draw per step, the resampler's uniforms), tracking *unnormalised* weights;
  resampling never (``ess_threshold=0``), always (``1``) or adaptively (``0.5``);
- a learned flow proposal, where the filter is stepped by hand on a root TensorDict
  to record the particles, and the weights are rebuilt from hand-written Gaussian
  densities and the proposal's density (checked by inverting its flow).

Gradients of the ELBO are compared with those of the hand computation, and they
must reach every parameter of an NF-DPF after a few optimiser steps.
"""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

from oldpf_td.data.lgssm import lgssm_params, simulate_lgssm
from oldpf_td.modules.dynamics import FlowDynamics
from oldpf_td.modules.filter import ParticleFilter, build_filter
from oldpf_td.modules.linear_gaussian import LGSSMParams, known_linear_gaussian
from oldpf_td.modules.maps import LinearMap
from oldpf_td.modules.measurement import GaussianMeasurement
from oldpf_td.modules.nfdpf import flow_proposal, nf_dpf
from oldpf_td.modules.noise import FullGaussianNoise
from oldpf_td.modules.priors import GaussianPrior
from oldpf_td.modules.resampling import Resampler
from oldpf_td.objectives import OnlineELBOLoss, SupervisedLoss

F64 = torch.float64
B, N, L, D = 2, 3, 4, 2
TOL = dict(rtol=1e-9, atol=1e-9)


# --- the model, the data and the hand-written filter -------------------------------------------


def _params() -> LGSSMParams:
    """A 2-D LGSSM with full covariances and moderate observation noise.

    ``A`` and ``C`` are exact in float32: ``LinearMap`` stores its weight in the default
    dtype before the filter is cast with ``.double()``.
    """
    return LGSSMParams(
        transition=torch.tensor([[0.875, 0.125], [-0.25, 0.75]], dtype=F64),
        transition_cov=torch.tensor([[0.5, 0.1], [0.1, 0.4]], dtype=F64),
        emission=torch.tensor([[1.0, 0.25], [0.0, 0.75]], dtype=F64),
        emission_cov=torch.tensor([[1.0, 0.25], [0.25, 0.75]], dtype=F64),
        initial_mean=torch.tensor([0.5, -0.5], dtype=F64),
        initial_cov=torch.eye(2, dtype=F64),
    )


def _data(steps: int = L, batch: int = B, seed: int = 7) -> TensorDict:
    return simulate_lgssm(_params(), batch, steps, generator=torch.Generator().manual_seed(seed))


def _known_filter(
    threshold: float, scheme: str = "systematic", proposal=None, learnable: bool = False
) -> ParticleFilter:
    """The filter with the true model (optionally with learnable A and C), float64."""
    p = _params()
    if learnable:
        dynamics = FlowDynamics(
            D, LinearMap(D, D, weight=p.transition, learnable=True), FullGaussianNoise(p.transition_cov)
        )
        measurement = GaussianMeasurement(
            D, D, LinearMap(D, D, weight=p.emission, learnable=True), FullGaussianNoise(p.emission_cov)
        )
        prior = GaussianPrior(p.initial_mean, p.initial_cov)
    else:
        dynamics, measurement, prior = known_linear_gaussian(p)
    pf = build_filter(
        dynamics=dynamics,
        measurement=measurement,
        prior=prior,
        num_particles=N,
        proposal=proposal,
        resampler=Resampler(scheme, ess_threshold=threshold),
    )
    return pf.double()


def _gauss_log_prob(residual: torch.Tensor, cov: torch.Tensor) -> torch.Tensor:
    """log N(residual; 0, cov), written out: -0.5 r^T cov^-1 r - 0.5 log det(2 pi cov)."""
    precision = torch.linalg.inv(cov)
    maha = torch.einsum("...i,ij,...j->...", residual, precision, residual)
    return -0.5 * maha - 0.5 * torch.logdet(2 * math.pi * cov)


def _uniforms(scheme: str, batch: int, n: int) -> torch.Tensor:
    """The resampler's positions in [0, 1), drawn with the same RNG call as the library."""
    grid = torch.arange(n, dtype=F64)
    if scheme == "systematic":
        return (grid + torch.rand(batch, 1, dtype=F64)) / n
    if scheme == "stratified":
        return (grid + torch.rand(batch, n, dtype=F64)) / n
    assert scheme == "multinomial"
    return torch.rand(batch, n, dtype=F64)


def _hand_bootstrap(
    y: torch.Tensor,
    threshold: float,
    scheme: str = "systematic",
    A: torch.Tensor | None = None,
    C: torch.Tensor | None = None,
    x0: torch.Tensor | None = None,
    log_w0: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """A bootstrap particle filter written from scratch, with unnormalised weights.

    Per step: ``x_t^i = A x~_{t-1}^i + chol(Q) eps``; ``w_t^i = w~_{t-1}^i p(y_t | x_t^i)``;
    the log-evidence term ``log(sum_i w_t^i / sum_j w~_{t-1}^j)``; then, if resampled,
    ``x~_t = x_t^{a^i}`` and ``w~_t^i = 1``, else ``w~_t = w_t``. Gradients (if ``A``/``C``
    require them) flow through the particle values, not through the ancestor indices.
    """
    p = _params()
    A = p.transition if A is None else A
    C = p.emission if C is None else C
    chol_q = torch.linalg.cholesky(p.transition_cov)
    batch, length, _ = y.shape
    if x0 is None:
        x = p.initial_mean + torch.randn(batch, N, D, dtype=F64) @ torch.linalg.cholesky(p.initial_cov).T
        log_w_tilde = torch.zeros(batch, N, dtype=F64)  # w~_0 = 1 (uniform; the scale cancels)
    else:
        x, log_w_tilde = x0, log_w0
    terms, estimates, resampled_flags, ess_values = [], [], [], []
    for t in range(length):
        x = x @ A.T + torch.randn(batch, N, D, dtype=F64) @ chol_q.T
        log_w = log_w_tilde + _gauss_log_prob(y[:, t, None, :] - x @ C.T, p.emission_cov)
        w, w_tilde = log_w.exp(), log_w_tilde.exp()
        terms.append(torch.log(w.sum(-1) / w_tilde.sum(-1)))
        normalised = w / w.sum(-1, keepdim=True)
        estimates.append((normalised.unsqueeze(-1) * x).sum(1))
        ess = 1.0 / normalised.square().sum(-1)
        ess_values.append(ess)
        if threshold <= 0:
            resampled = torch.zeros(batch, dtype=torch.bool)
            log_w_tilde = log_w
        else:
            cdf = torch.cumsum(normalised.detach(), -1)
            ancestors = torch.searchsorted(cdf / cdf[:, -1:], _uniforms(scheme, batch, N), right=True)
            ancestors = ancestors.clamp(max=N - 1)
            resampled = torch.ones(batch, dtype=torch.bool) if threshold >= 1 else ess < threshold * N
            chosen = torch.gather(x, 1, ancestors.unsqueeze(-1).expand(-1, -1, D))
            x = torch.where(resampled[:, None, None], chosen, x)
            log_w_tilde = torch.where(resampled[:, None], torch.zeros_like(log_w), log_w)
        resampled_flags.append(resampled)
    return {
        "terms": torch.stack(terms, 1),
        "estimate": torch.stack(estimates, 1),
        "resampled": torch.stack(resampled_flags, 1),
        "ess": torch.stack(ess_values, 1),
        "x": x,
        "log_w": log_w_tilde,
    }


# --- the ELBO against the brute-force Eq. (loss): bootstrap, known model -----------------------


@pytest.mark.parametrize(
    "threshold, scheme",
    [
        (0.0, "systematic"),
        (1.0, "systematic"),
        (1.0, "multinomial"),
        (1.0, "stratified"),
        (0.5, "systematic"),
    ],
)
def test_elbo_equals_hand_computed_eq_loss_bootstrap(threshold: float, scheme: str) -> None:
    window = _data()
    y = window["observation"]
    pf = _known_filter(threshold, scheme)
    torch.manual_seed(3)
    out = OnlineELBOLoss(pf)(window)
    torch.manual_seed(3)
    hand = _hand_bootstrap(y, threshold, scheme)
    assert torch.allclose(out["estimate"], hand["estimate"], **TOL), "particle draws were not replicated"
    terms = hand["terms"]
    assert torch.allclose(out["log_evidence"], terms, **TOL)
    assert torch.allclose(out["loss_elbo"], -terms.sum() / B, **TOL)
    assert torch.allclose(out["elbo"], terms.sum(1).mean(), **TOL)
    assert torch.allclose(out["ess_mean"], hand["ess"].mean(), **TOL)
    assert out["resampling_rate"].item() == pytest.approx(hand["resampled"].double().mean().item())
    assert out["degenerate_steps"].item() == 0
    final = out["particles"]
    assert final.batch_size == torch.Size([B, N])
    assert torch.allclose(final["x"], hand["x"], **TOL)
    assert torch.allclose(final["log_weight"], torch.log_softmax(hand["log_w"], -1), **TOL)
    if threshold == 0.0:
        assert not hand["resampled"].any()
        # never resampled: the terms telescope to log(sum_i w_L^i / N) of the product of likelihoods
        assert torch.allclose(terms.sum(1), torch.logsumexp(hand["log_w"], -1) - math.log(N), **TOL)
    elif threshold == 1.0:
        assert hand["resampled"].all()
    else:
        flags = hand["resampled"]
        assert flags.any() and not flags.all(), "the adaptive case should mix resampled and kept steps"


def test_elbo_over_two_windows_carries_the_weights() -> None:
    """Without resampling, window 2 must divide by the carried (non-uniform) w~_L."""
    data = _data(steps=2 * L)
    pf = _known_filter(0.0)
    loss = OnlineELBOLoss(pf)
    torch.manual_seed(11)
    first = loss(data[:, :L])
    second = loss(data[:, L:], first["particles"])
    torch.manual_seed(11)
    hand = _hand_bootstrap(data["observation"], 0.0)
    both = torch.cat([first["log_evidence"], second["log_evidence"]], 1)
    assert torch.allclose(both, hand["terms"], **TOL)
    assert torch.allclose(second["loss_elbo"], -hand["terms"][:, L:].sum() / B, **TOL)
    # the carried weights are not uniform: a reset to uniform would change the second window
    assert not torch.allclose(first["particles"]["log_weight"], torch.full((B, N), -math.log(N), dtype=F64))


@pytest.mark.parametrize("threshold", [0.0, 1.0])
def test_elbo_gradient_matches_hand_computation(threshold: float) -> None:
    """d loss / d(A, C): through reparameterised particles and resampled values, not the indices."""
    window = _data()
    pf = _known_filter(threshold, learnable=True)
    torch.manual_seed(5)
    out = OnlineELBOLoss(pf)(window)
    params = dict(pf.named_parameters())
    a_name = next(n for n in params if "propose.dynamics.mean_map" in n and n.endswith("weight"))
    c_name = next(n for n in params if "likelihood.measurement.mean_map" in n and n.endswith("weight"))
    grad_a, grad_c = torch.autograd.grad(out["loss_elbo"], [params[a_name], params[c_name]])
    A = _params().transition.clone().requires_grad_(True)
    C = _params().emission.clone().requires_grad_(True)
    torch.manual_seed(5)
    hand = _hand_bootstrap(window["observation"], threshold, A=A, C=C)
    hand_a, hand_c = torch.autograd.grad(-hand["terms"].sum() / B, [A, C])
    assert torch.allclose(grad_a, hand_a, rtol=1e-7, atol=1e-9)
    assert torch.allclose(grad_c, hand_c, rtol=1e-7, atol=1e-9)
    assert grad_a.abs().sum() > 0 and grad_c.abs().sum() > 0


# --- the ELBO against the brute-force Eq. (loss): a learned flow proposal ----------------------


def _flow_filter(threshold: float, seed: int = 0) -> ParticleFilter:
    torch.manual_seed(seed)
    proposal = flow_proposal(D, D, hidden=(8,), num_blocks=2, scale=0.7)
    with torch.no_grad():  # identity-initialised flows: perturb so that every block acts
        for parameter in proposal.parameters():
            parameter.add_(0.1 * torch.randn_like(parameter))
    return _known_filter(threshold, "multinomial", proposal=proposal)


@pytest.mark.parametrize("threshold", [0.0, 0.5, 1.0])
def test_elbo_equals_hand_computed_eq_loss_flow_proposal(threshold: float) -> None:
    window = _data()
    y = window["observation"]
    pf = _flow_filter(threshold)
    proposal = pf.step.module["propose"].proposal
    torch.manual_seed(21)
    out = OnlineELBOLoss(pf)(window)

    # replay the filter step by step, recording every particle
    torch.manual_seed(21)
    root = TensorDict({"particles": pf.init_particles(B)}, batch_size=[B])
    records = []
    with torch.no_grad():
        for t in range(L):
            x_prev = root["particles", "x"].clone()
            root.set("observation", y[:, t])
            root = pf.step(root)
            records.append(
                {
                    "x_prev": x_prev,
                    "x": root["candidates", "x"].clone(),
                    "log_q": root["log_proposal"].clone(),
                    "x_next": root["particles", "x"].clone(),
                    "resampled": root["resampled"].clone(),
                }
            )

    p = _params()
    log_w_tilde = torch.zeros(B, N, dtype=F64)
    terms, flags = [], []
    for t, rec in enumerate(records):
        x, x_prev = rec["x"], rec["x_prev"]
        # the proposal's density of its own draw, by inverting its flow
        independent = proposal.log_prob(x, x_prev, y[:, t]).detach()
        assert torch.allclose(rec["log_q"], independent, rtol=1e-8, atol=1e-8)
        log_transition = _gauss_log_prob(x - x_prev @ p.transition.T, p.transition_cov)
        log_likelihood = _gauss_log_prob(y[:, t, None, :] - x @ p.emission.T, p.emission_cov)
        log_w = log_w_tilde + log_likelihood + log_transition - rec["log_q"]
        terms.append(torch.logsumexp(log_w, -1) - torch.logsumexp(log_w_tilde, -1))
        normalised = torch.softmax(log_w, -1)
        ess = 1.0 / normalised.square().sum(-1)
        resampled = torch.ones(B, dtype=torch.bool) if threshold >= 1 else ess < threshold * N
        assert torch.equal(rec["resampled"], resampled), f"step {t}: resampling decision"
        flags.append(resampled)
        for b in range(B):
            if resampled[b]:  # every resampled particle is one of the candidates
                match = (rec["x_next"][b, :, None, :] == x[b, None, :, :]).all(-1).any(-1)
                assert match.all(), f"step {t}, stream {b}: resampled particle not among the candidates"
            else:
                assert torch.equal(rec["x_next"][b], x[b])
        log_w_tilde = torch.where(resampled[:, None], torch.zeros_like(log_w), log_w)
        if t + 1 < L:
            assert torch.equal(records[t + 1]["x_prev"], rec["x_next"])
    terms = torch.stack(terms, 1)
    flags = torch.stack(flags, 1)
    assert torch.allclose(out["log_evidence"], terms, **TOL)
    assert torch.allclose(out["loss_elbo"], -terms.sum() / B, **TOL)
    assert out["resampling_rate"].item() == pytest.approx(flags.double().mean().item())
    if threshold == 0.5:
        assert flags.any() and not flags.all(), "the adaptive case should mix resampled and kept steps"


# --- the ELBO's contract ------------------------------------------------------------------------


def test_elbo_output_keys_shapes_and_detached_particles() -> None:
    window = _data()
    pf = _known_filter(1.0, learnable=True)
    torch.manual_seed(0)
    out = OnlineELBOLoss(pf)(window)
    assert out.batch_size == torch.Size([])
    expected = {
        "loss_elbo",
        "elbo",
        "ess_mean",
        "resampling_rate",
        "degenerate_steps",
        "estimate",
        "log_evidence",
        "particles",
    }
    assert expected <= set(out.keys())
    assert out["loss_elbo"].shape == () and out["loss_elbo"].requires_grad
    assert out["estimate"].shape == (B, L, D) and not out["estimate"].requires_grad
    assert out["log_evidence"].shape == (B, L) and not out["log_evidence"].requires_grad
    assert not out["elbo"].requires_grad
    particles = out["particles"]
    assert particles.batch_size == torch.Size([B, N])
    for key in ("x", "log_weight"):
        assert not particles[key].requires_grad and particles[key].grad_fn is None, key
    # the loss's graph is intact and reaches the parameters
    out["loss_elbo"].backward()
    assert all(p.grad is not None for p in pf.parameters() if p.requires_grad)


def test_elbo_keys_are_configurable() -> None:
    window = _data()
    pf = _known_filter(1.0)
    loss = OnlineELBOLoss(pf)
    torch.manual_seed(1)
    reference = loss(window)
    loss.set_keys(observation="obs")
    renamed = TensorDict({"obs": window["observation"]}, batch_size=window.batch_size)
    torch.manual_seed(1)
    out = loss(renamed)
    assert torch.equal(out["loss_elbo"], reference["loss_elbo"])
    with pytest.raises(KeyError, match="obs"):
        loss(window)  # "observation" is no longer the key that is read


def test_elbo_sampling_stays_random() -> None:
    """LossModule runs forward in DETERMINISTIC mode by default; the ELBO must still sample."""
    window = _data()
    loss = OnlineELBOLoss(_flow_filter(1.0))
    torch.manual_seed(0)
    a = loss(window)["loss_elbo"]
    torch.manual_seed(1)
    b = loss(window)["loss_elbo"]
    torch.manual_seed(0)
    c = loss(window)["loss_elbo"]
    assert not torch.equal(a, b)
    assert torch.equal(a, c)


def test_elbo_never_reads_the_state() -> None:
    data = _data()
    loss = OnlineELBOLoss(_known_filter(1.0))
    torch.manual_seed(4)
    with_state = loss(data)
    torch.manual_seed(4)
    without = loss(data.exclude("state"))
    garbage = data.clone()
    garbage["state"] = torch.full_like(garbage["state"], float("nan"))
    torch.manual_seed(4)
    with_garbage = loss(garbage)
    assert torch.equal(with_state["loss_elbo"], without["loss_elbo"])
    assert torch.equal(with_state["loss_elbo"], with_garbage["loss_elbo"])
    assert torch.isfinite(with_garbage["loss_elbo"])


def test_elbo_ensemble_sums_member_means() -> None:
    data = _data(batch=4)
    loss = OnlineELBOLoss(_known_filter(1.0), ensemble_size=2)
    torch.manual_seed(2)
    out = loss(data)
    per_stream = out["log_evidence"].sum(1)
    expected = -(per_stream[:2].mean() + per_stream[2:].mean())
    assert torch.allclose(out["loss_elbo"], expected, **TOL)


def test_elbo_rejects_bad_windows() -> None:
    loss = OnlineELBOLoss(_known_filter(1.0))
    empty = TensorDict({"observation": torch.zeros(B, 0, D, dtype=F64)}, batch_size=[B, 0])
    with pytest.raises(ValueError, match="L must be >= 1"):
        loss(empty)
    flat = TensorDict({"observation": torch.zeros(B, D, dtype=F64)}, batch_size=[B])
    with pytest.raises(ValueError, match=r"\[B, L\]"):
        loss(flat)
    deep = TensorDict({"observation": torch.zeros(B, L, 1, D, dtype=F64)}, batch_size=[B, L, 1])
    with pytest.raises(ValueError, match=r"\[B, L\]"):
        loss(deep)
    with pytest.raises(KeyError, match="observation"):
        loss(TensorDict({"y": torch.zeros(B, L, D, dtype=F64)}, batch_size=[B, L]))
    wrong_dim = TensorDict({"observation": torch.zeros(B, L, D + 1, dtype=F64)}, batch_size=[B, L])
    with pytest.raises(ValueError, match="expected shape"):
        loss(wrong_dim)
    particles = _known_filter(1.0).init_particles(B + 1)
    with pytest.raises(ValueError, match="particles"):
        loss(_data(), particles)


# --- the supervised loss -------------------------------------------------------------------------


@pytest.mark.parametrize("error", ["mse", "rmse"])
def test_supervised_loss_equals_hand_computation(error: str) -> None:
    data = _data()
    loss = SupervisedLoss(_known_filter(1.0), error=error)
    torch.manual_seed(9)
    out = loss(data)
    torch.manual_seed(9)
    hand = _hand_bootstrap(data["observation"], 1.0)
    assert torch.allclose(out["estimate"], hand["estimate"], **TOL)
    squared = (hand["estimate"] - data["state"]).square().sum(-1)  # ||x_hat_t - x_t||^2
    expected = squared.mean() if error == "mse" else squared.mean().sqrt()
    assert torch.allclose(out["loss_supervised"], expected, **TOL)
    assert out["loss_supervised"].requires_grad is False  # a known model has no parameters
    assert not out["particles"]["x"].requires_grad


def test_supervised_loss_mse_rmse_relation_and_gradients() -> None:
    data = _data()
    pf = _known_filter(1.0, learnable=True)
    torch.manual_seed(9)
    mse = SupervisedLoss(pf, "mse")(data)["loss_supervised"]
    torch.manual_seed(9)
    rmse = SupervisedLoss(pf, "rmse")(data)["loss_supervised"]
    assert torch.allclose(rmse, mse.sqrt(), **TOL)
    rmse.backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in pf.parameters() if p.requires_grad)


def test_supervised_loss_ensemble_sums_member_losses() -> None:
    data = _data(batch=4)
    torch.manual_seed(6)
    out = SupervisedLoss(_known_filter(1.0), "rmse", ensemble_size=2)(data)
    squared = (out["estimate"] - data["state"]).square().sum(-1)
    expected = squared[:2].mean().sqrt() + squared[2:].mean().sqrt()
    assert torch.allclose(out["loss_supervised"], expected, **TOL)
    members = torch.stack([squared[:2].mean().sqrt(), squared[2:].mean().sqrt()])
    assert torch.allclose(out["loss_per_member"], members, **TOL) and not out["loss_per_member"].requires_grad


def test_supervised_loss_without_state_raises_clear_key_error() -> None:
    loss = SupervisedLoss(_known_filter(1.0))
    with pytest.raises(KeyError, match="ground-truth key 'state'"):
        loss(_data().exclude("state"))


def test_supervised_loss_state_key_is_configurable() -> None:
    data = _data()
    loss = SupervisedLoss(_known_filter(1.0))
    loss.set_keys(state="truth", observation="obs")
    renamed = TensorDict({"obs": data["observation"], "truth": data["state"]}, batch_size=data.batch_size)
    reference_loss = SupervisedLoss(_known_filter(1.0))  # built first: building draws random numbers
    torch.manual_seed(0)
    out = loss(renamed)
    torch.manual_seed(0)
    reference = reference_loss(data)
    assert torch.equal(out["loss_supervised"], reference["loss_supervised"])
    with pytest.raises(KeyError, match="'truth'"):
        loss(TensorDict({"obs": data["observation"]}, batch_size=data.batch_size))


def test_supervised_loss_rejects_bad_inputs() -> None:
    with pytest.raises(ValueError, match="'mse' or 'rmse'"):
        SupervisedLoss(_known_filter(1.0), error="mae")
    data = _data()
    bad = TensorDict(
        {"observation": data["observation"], "state": torch.zeros(B, L, D + 1, dtype=F64)},
        batch_size=[B, L],
    )
    with pytest.raises(ValueError, match="'state': expected shape"):
        SupervisedLoss(_known_filter(1.0))(bad)
    with pytest.raises(ValueError, match=r"\[B, L\]"):
        SupervisedLoss(_known_filter(1.0))(data[:, 0])


# --- gradients reach every parameter of the NF-DPF ---------------------------------------------


def test_elbo_gradients_reach_every_nf_dpf_parameter() -> None:
    """Identity-initialised flows have zero last layers: the first backward leaves the
    earlier layers' gradients at zero; after a few optimiser steps every parameter of the
    dynamic, proposal and measurement models must receive a non-zero gradient."""
    torch.manual_seed(0)
    params = lgssm_params(D, "online", "paper")
    data = simulate_lgssm(params, 4, 2 * L, generator=torch.Generator().manual_seed(1))
    pf = nf_dpf(D, D, GaussianPrior(torch.zeros(D), torch.eye(D)), num_particles=16, hidden=(8,))
    loss = OnlineELBOLoss(pf)
    named = {n: p for n, p in pf.named_parameters() if p.requires_grad}
    groups = {g: [n for n in named if g in n] for g in ("dynamics", "proposal", "measurement")}
    assert all(groups.values()), groups
    assert sum(len(v) for v in groups.values()) == len(named)
    optimizer = torch.optim.Adam(named.values(), lr=0.01)
    for _ in range(3):
        optimizer.zero_grad()
        loss(data)["loss_elbo"].backward()
        optimizer.step()
    optimizer.zero_grad()
    out = loss(data)
    assert torch.isfinite(out["loss_elbo"])
    out["loss_elbo"].backward()
    missing = [n for n, p in named.items() if p.grad is None]
    zero = [n for n, p in named.items() if p.grad is not None and not bool(p.grad.abs().sum() > 0)]
    non_finite = [
        n for n, p in named.items() if p.grad is not None and not bool(torch.isfinite(p.grad).all())
    ]
    assert not missing, f"no gradient for: {missing}"
    assert not zero, f"identically zero gradient for: {zero}"
    assert not non_finite, f"non-finite gradient for: {non_finite}"


def test_window_likelihood_fits_the_labels_and_records_the_filter() -> None:
    """``WindowLikelihoodLoss``: its loss is the exact mean Gaussian log-density of the
    window's labelled transitions and observations under the linear Gaussian model (computed by
    hand), its gradient is that of the teacher-forced loss alone, and what it records (the
    estimates, the evidence, the carried particles) is the filter's pass, draw for draw."""
    from oldpf_td.objectives import ComponentLikelihoodLoss, WindowLikelihoodLoss

    pf = _known_filter(1.0, learnable=True)
    window = _data()
    p = _params()
    x, y = window.get("state"), window.get("observation")
    transition = _gauss_log_prob(x[:, 1:] - x[:, :-1] @ p.transition.mT, p.transition_cov)
    emission = _gauss_log_prob(y[:, 1:] - x[:, 1:] @ p.emission.mT, p.emission_cov)
    torch.manual_seed(3)
    out = WindowLikelihoodLoss(pf)(window)
    torch.testing.assert_close(out["loss_likelihood"], -(transition + emission).mean())
    torch.manual_seed(3)
    filtered = OnlineELBOLoss(pf)(window)
    for key in ("estimate", "log_evidence"):
        assert torch.equal(out[key], filtered[key])
    assert torch.equal(out["particles", "x"], filtered["particles", "x"])
    assert "loss_elbo" not in out.keys()
    out["loss_likelihood"].backward()
    grads = {name: param.grad.clone() for name, param in pf.named_parameters() if param.grad is not None}
    pf.zero_grad()
    ComponentLikelihoodLoss(pf)(window)["loss_likelihood"].backward()
    alone = {name: param.grad for name, param in pf.named_parameters() if param.grad is not None}
    assert grads.keys() == alone.keys() and len(grads) == 2  # A and C
    for name in grads:
        assert torch.equal(grads[name], alone[name])
