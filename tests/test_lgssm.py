"""Tests of the LGSSM parameters and simulator (oldpf_td.data.lgssm)."""

from __future__ import annotations

import math

import pytest
import torch

from oldpf_td.data.lgssm import lgssm_params, simulate_lgssm, simulate_lgssm_with_initial
from oldpf_td.modules.linear_gaussian import LGSSMParams


def _expected(d: int, stage: str, variant: str) -> dict[str, list]:
    """The protocol table, entry by entry, as nested Python lists."""
    base = 0.42 if stage == "pretrain" else 0.2
    eye = [[1.0 if i == j else 0.0 for j in range(d)] for i in range(d)]
    theta2 = {("paper", "pretrain"): 0.5, ("paper", "online"): 10.0}.get((variant, stage), 10.0)
    r = 0.1 if variant == "paper" else math.sqrt(0.1)
    if variant == "code" and stage == "online":
        m0 = [3.0] * d
        p0 = [[2.0 + (1.0 if i == j else 0.0) for j in range(d)] for i in range(d)]
    else:
        m0 = [0.0] * d
        p0 = eye
    return {
        "transition": [[base ** (abs(i - j) + 1) for j in range(d)] for i in range(d)],
        "transition_cov": eye,
        "emission": [[theta2 * e for e in row] for row in eye],
        "emission_cov": [[r * e for e in row] for row in eye],
        "initial_mean": m0,
        "initial_cov": p0,
    }


@pytest.mark.parametrize("d", [1, 2, 5, 10])
@pytest.mark.parametrize("stage", ["pretrain", "online"])
@pytest.mark.parametrize("variant", ["paper", "code"])
def test_parameter_values_follow_the_protocol(d, stage, variant):
    params = lgssm_params(d, stage=stage, variant=variant, dtype=torch.float64)
    for name, value in _expected(d, stage, variant).items():
        got = getattr(params, name)
        assert got.dtype == torch.float64
        torch.testing.assert_close(got, torch.tensor(value, dtype=torch.float64), rtol=1e-14, atol=0)
    assert params.state_dim == d and params.obs_dim == d


def test_spot_values():
    # A few literal numbers, in case the formula-based table above shared a mistake.
    code_online = lgssm_params(3, "online", "code", dtype=torch.float64)
    assert code_online.transition[0, 2].item() == pytest.approx(0.008)
    assert code_online.emission_cov[1, 1].item() == pytest.approx(0.31622776601683794)
    assert code_online.initial_cov[0, 1].item() == 2.0 and code_online.initial_cov[2, 2].item() == 3.0
    paper_pre = lgssm_params(3, "pretrain", "paper", dtype=torch.float64)
    assert paper_pre.transition[2, 0].item() == pytest.approx(0.42**3)
    assert paper_pre.emission[0, 0].item() == 0.5
    assert paper_pre.emission_cov[0, 0].item() == pytest.approx(0.1)
    assert lgssm_params(3, "pretrain", "code").emission[2, 2].item() == 10.0
    assert lgssm_params(3).transition.dtype == torch.float32


def test_to_casts_every_tensor():
    params = lgssm_params(2).to(dtype=torch.float64)
    assert {params.transition.dtype, params.initial_cov.dtype, params.emission_cov.dtype} == {torch.float64}


def _joint_moments(params: LGSSMParams):
    """Exact mean and covariance of (x_0, x_1, y_1)."""
    a, q, c, r = params.transition, params.transition_cov, params.emission, params.emission_cov
    m0, p0 = params.initial_mean, params.initial_cov
    dx, dy = params.state_dim, params.obs_dim
    # (x0, x1, y1) = L (x0, w1, v1) with independent blocks.
    eye_x = torch.eye(dx, dtype=a.dtype)
    zeros = torch.zeros
    lin = torch.cat(
        [
            torch.cat([eye_x, zeros(dx, dx, dtype=a.dtype), zeros(dx, dy, dtype=a.dtype)], 1),
            torch.cat([a, eye_x, zeros(dx, dy, dtype=a.dtype)], 1),
            torch.cat([c @ a, c, torch.eye(dy, dtype=a.dtype)], 1),
        ],
        0,
    )
    mean_z = torch.cat([m0, zeros(dx, dtype=a.dtype), zeros(dy, dtype=a.dtype)])
    cov_z = torch.block_diag(p0, q, r)
    return lin @ mean_z, lin @ cov_z @ lin.T


def _random_model() -> LGSSMParams:
    """A non-symmetric A and a non-square C, so that transposition mistakes show."""
    gen = torch.Generator().manual_seed(11)

    def spd(n: int) -> torch.Tensor:
        m = torch.randn(n, n, generator=gen, dtype=torch.float64)
        return m @ m.T + 0.3 * torch.eye(n, dtype=torch.float64)

    return LGSSMParams(
        transition=torch.randn(3, 3, generator=gen, dtype=torch.float64),
        transition_cov=spd(3),
        emission=torch.randn(2, 3, generator=gen, dtype=torch.float64),
        emission_cov=spd(2),
        initial_mean=torch.randn(3, generator=gen, dtype=torch.float64),
        initial_cov=spd(3),
    )


@pytest.mark.parametrize(("stage", "variant"), [("online", "code"), ("pretrain", "paper"), (None, None)])
def test_simulator_moments(stage, variant):
    if stage is None:
        params = _random_model()
    else:
        params = lgssm_params(3, stage=stage, variant=variant, dtype=torch.float64)
    n = 20000
    data, x0 = simulate_lgssm_with_initial(params, n, 3, generator=torch.Generator().manual_seed(123))
    samples = torch.cat([x0, data["state"][:, 0], data["observation"][:, 0]], dim=1)
    mean, cov = _joint_moments(params)

    emp_mean = samples.mean(0)
    centred = samples - emp_mean
    emp_cov = centred.T @ centred / (n - 1)
    sd = cov.diagonal().sqrt()
    # Monte Carlo standard errors: mean sqrt(S_ii / n); covariance entry
    # sqrt((S_ii S_jj + S_ij^2) / n) for Gaussian data.
    se_mean = sd / math.sqrt(n)
    se_cov = ((sd[:, None] ** 2 * sd[None, :] ** 2 + cov**2) / n).sqrt()
    assert ((emp_mean - mean).abs() <= 5 * se_mean).all(), (emp_mean, mean)
    assert ((emp_cov - cov).abs() <= 5 * se_cov).all(), (emp_cov - cov) / se_cov


def test_simulator_later_steps_follow_the_transition():
    # x_3 - A x_2 is N(0, Q) and independent of x_2; y_3 - C x_3 is N(0, R).
    params = lgssm_params(2, stage="online", variant="code", dtype=torch.float64)
    n = 20000
    data = simulate_lgssm(params, n, 3, generator=torch.Generator().manual_seed(5))
    x2, x3, y3 = data["state"][:, 1], data["state"][:, 2], data["observation"][:, 2]
    w = x3 - x2 @ params.transition.T
    v = y3 - x3 @ params.emission.T
    for noise, cov in ((w, params.transition_cov), (v, params.emission_cov)):
        emp = noise.T @ noise / n
        se = ((cov.diagonal()[:, None] * cov.diagonal()[None, :] + cov**2) / n).sqrt()
        assert ((emp - cov).abs() <= 5 * se).all()
    cross = (w.T @ (x2 - x2.mean(0))) / n
    assert (cross.abs() <= 5 * (x2.var(0).sqrt()[None, :] / math.sqrt(n))).all()


def test_same_seed_same_data_and_shapes():
    params = lgssm_params(4)
    a = simulate_lgssm(params, 5, 7, generator=torch.Generator().manual_seed(0))
    b = simulate_lgssm(params, 5, 7, generator=torch.Generator().manual_seed(0))
    c = simulate_lgssm(params, 5, 7, generator=torch.Generator().manual_seed(1))
    d, x0 = simulate_lgssm_with_initial(params, 5, 7, generator=torch.Generator().manual_seed(0))
    assert a.batch_size == torch.Size([5, 7])
    assert a["state"].shape == (5, 7, 4) and a["observation"].shape == (5, 7, 4) and x0.shape == (5, 4)
    assert a["state"].dtype == torch.float32
    assert torch.equal(a["state"], b["state"]) and torch.equal(a["observation"], b["observation"])
    assert torch.equal(a["state"], d["state"]) and torch.equal(a["observation"], d["observation"])
    assert not torch.equal(a["state"], c["state"])


def test_non_square_model_simulates():
    params = LGSSMParams(
        transition=0.5 * torch.eye(3),
        transition_cov=torch.eye(3),
        emission=torch.ones(2, 3),
        emission_cov=torch.eye(2),
        initial_mean=torch.zeros(3),
        initial_cov=torch.eye(3),
    )
    data = simulate_lgssm(params, 2, 4, generator=torch.Generator().manual_seed(0))
    assert data["state"].shape == (2, 4, 3) and data["observation"].shape == (2, 4, 2)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"d": 2, "stage": "train"}, "stage: expected one of \\('pretrain', 'online'\\), got 'train'"),
        ({"d": 2, "variant": "both"}, "variant: expected one of \\('paper', 'code'\\), got 'both'"),
        ({"d": 0}, "d: expected a positive int, got 0"),
    ],
)
def test_lgssm_params_rejects_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        lgssm_params(**kwargs)


def _good() -> dict[str, torch.Tensor]:
    return {
        "transition": torch.eye(3),
        "transition_cov": torch.eye(3),
        "emission": torch.ones(2, 3),
        "emission_cov": torch.eye(2),
        "initial_mean": torch.zeros(3),
        "initial_cov": torch.eye(3),
    }


@pytest.mark.parametrize(
    ("name", "value", "match"),
    [
        ("transition", torch.ones(3, 2), "transition: expected shape \\(dx, dx\\), got \\(3, 2\\)"),
        ("transition_cov", torch.eye(2), "transition_cov: expected shape \\(3, 3\\), got \\(2, 2\\)"),
        ("emission", torch.ones(2, 4), "emission: expected shape \\(dy, 3\\), got \\(2, 4\\)"),
        ("emission_cov", torch.eye(3), "emission_cov: expected shape \\(2, 2\\), got \\(3, 3\\)"),
        ("initial_mean", torch.zeros(3, 1), "initial_mean: expected shape \\(3,\\), got \\(3, 1\\)"),
        ("initial_cov", torch.eye(4), "initial_cov: expected shape \\(3, 3\\), got \\(4, 4\\)"),
        ("initial_cov", torch.eye(3, dtype=torch.float64), "expected one dtype"),
        ("emission", torch.ones(2, 3, dtype=torch.int64), "emission: expected a floating-point tensor"),
    ],
)
def test_params_reject_bad_shapes(name, value, match):
    kwargs = _good()
    kwargs[name] = value
    with pytest.raises(ValueError, match=match):
        LGSSMParams(**kwargs)


def test_simulate_rejects_bad_arguments():
    params = lgssm_params(2)
    with pytest.raises(ValueError, match="batch_size: expected a positive int, got 0"):
        simulate_lgssm(params, 0, 3)
    with pytest.raises(ValueError, match="num_steps: expected a positive int, got -1"):
        simulate_lgssm(params, 2, -1)
    with pytest.raises(ValueError, match="params: expected LGSSMParams"):
        simulate_lgssm({"A": 1}, 2, 3)
    kwargs = _good()
    kwargs["transition_cov"] = -torch.eye(3)
    with pytest.raises(ValueError, match="transition_cov: expected a symmetric positive-definite matrix"):
        simulate_lgssm(LGSSMParams(**kwargs), 2, 3)
