"""Tests of the Kalman filter (oldpf_td.data.kalman) against brute-force joint Gaussians."""

from __future__ import annotations

import pytest
import torch
from torch.distributions import MultivariateNormal

from oldpf_td.data.kalman import kalman_filter
from oldpf_td.data.lgssm import lgssm_params, simulate_lgssm
from oldpf_td.modules.linear_gaussian import LGSSMParams

DX, DY, T = 3, 2, 4


def _spd(n: int, gen: torch.Generator) -> torch.Tensor:
    m = torch.randn(n, n, generator=gen, dtype=torch.float64)
    return m @ m.T + 0.5 * torch.eye(n, dtype=torch.float64)


def _random_model(seed: int = 0) -> LGSSMParams:
    gen = torch.Generator().manual_seed(seed)
    return LGSSMParams(
        transition=0.6 * torch.randn(DX, DX, generator=gen, dtype=torch.float64),
        transition_cov=_spd(DX, gen),
        emission=torch.randn(DY, DX, generator=gen, dtype=torch.float64),
        emission_cov=_spd(DY, gen),
        initial_mean=torch.randn(DX, generator=gen, dtype=torch.float64),
        initial_cov=_spd(DX, gen),
    )


def _joint(params: LGSSMParams, steps: int):
    """Exact mean and covariance of (x_1, ..., x_T, y_1, ..., y_T), stacked.

    Every x_t and y_t is a linear map of the independent Gaussians
    z = (x_0, w_1..w_T, v_1..v_T).
    """
    a, c = params.transition, params.emission
    nz = DX + steps * DX + steps * DY
    x_maps = []
    prev = torch.zeros(DX, nz, dtype=torch.float64)
    prev[:, :DX] = torch.eye(DX, dtype=torch.float64)
    for t in range(steps):
        cur = a @ prev
        cur[:, DX + t * DX : DX + (t + 1) * DX] += torch.eye(DX, dtype=torch.float64)
        x_maps.append(cur)
        prev = cur
    y_maps = []
    for t in range(steps):
        cur = c @ x_maps[t]
        off = DX + steps * DX + t * DY
        cur[:, off : off + DY] += torch.eye(DY, dtype=torch.float64)
        y_maps.append(cur)
    lin = torch.cat(x_maps + y_maps, dim=0)
    mean_z = torch.zeros(nz, dtype=torch.float64)
    mean_z[:DX] = params.initial_mean
    cov_z = torch.block_diag(
        params.initial_cov, *([params.transition_cov] * steps), *([params.emission_cov] * steps)
    )
    return lin @ mean_z, lin @ cov_z @ lin.T


def _x_index(t: int) -> list[int]:  # t = 1..T
    return list(range((t - 1) * DX, t * DX))


def _y_index(t: int, steps: int) -> list[int]:
    return list(range(steps * DX + (t - 1) * DY, steps * DX + t * DY))


def _condition(mean, cov, target: list[int], given: list[int], values: torch.Tensor):
    """Mean and covariance of mean[target] given mean[given] = values."""
    if not given:
        return mean[target], cov[target][:, target]
    s_gg = cov[given][:, given]
    s_tg = cov[target][:, given]
    gain = torch.linalg.solve(s_gg, s_tg.T).T
    m = mean[target] + gain @ (values - mean[given])
    p = cov[target][:, target] - gain @ s_tg.T
    return m, p


def _log_marginal(mean, cov, given: list[int], values: torch.Tensor) -> torch.Tensor:
    if not given:
        return torch.zeros((), dtype=torch.float64)
    return MultivariateNormal(mean[given], cov[given][:, given]).log_prob(values)


@pytest.fixture
def model_and_data():
    params = _random_model(0)
    y = simulate_lgssm(params, 1, T, generator=torch.Generator().manual_seed(7))["observation"]
    return params, y


def test_log_likelihood_and_filtering_match_the_joint_gaussian(model_and_data):
    params, y = model_and_data
    res = kalman_filter(params, y)
    mean, cov = _joint(params, T)
    y_flat = y[0].reshape(-1)

    all_y = [i for t in range(1, T + 1) for i in _y_index(t, T)]
    exact = MultivariateNormal(mean[all_y], cov[all_y][:, all_y]).log_prob(y_flat)
    torch.testing.assert_close(res.log_likelihood[0], exact, rtol=0, atol=1e-8)

    for t in range(1, T + 1):
        given = [i for s in range(1, t + 1) for i in _y_index(s, T)]
        before = [i for s in range(1, t) for i in _y_index(s, T)]
        m, p = _condition(mean, cov, _x_index(t), given, y_flat[: t * DY])
        torch.testing.assert_close(res.means[0, t - 1], m, rtol=0, atol=1e-9)
        torch.testing.assert_close(res.covs[0, t - 1], p, rtol=0, atol=1e-9)
        m_pred, p_pred = _condition(mean, cov, _x_index(t), before, y_flat[: (t - 1) * DY])
        torch.testing.assert_close(res.predicted_means[0, t - 1], m_pred, rtol=0, atol=1e-9)
        torch.testing.assert_close(res.predicted_covs[0, t - 1], p_pred, rtol=0, atol=1e-9)
        inc = _log_marginal(mean, cov, given, y_flat[: t * DY]) - _log_marginal(
            mean, cov, before, y_flat[: (t - 1) * DY]
        )
        torch.testing.assert_close(res.log_likelihood_increments[0, t - 1], inc, rtol=0, atol=1e-8)
    torch.testing.assert_close(res.log_likelihood, res.log_likelihood_increments.sum(-1))


@pytest.mark.parametrize("missing", [[1], [0, 3], [3]])
def test_missing_observation_equals_dropping_it(model_and_data, missing):
    params, y = model_and_data
    y_miss = y.clone()
    for t in missing:  # 0-based time index
        y_miss[0, t] = float("nan")
    res = kalman_filter(params, y_miss)
    mean, cov = _joint(params, T)
    kept = [t for t in range(1, T + 1) if t - 1 not in missing]
    given = [i for t in kept for i in _y_index(t, T)]
    values = torch.cat([y[0, t - 1] for t in kept])
    exact = _log_marginal(mean, cov, given, values)
    torch.testing.assert_close(res.log_likelihood[0], exact, rtol=0, atol=1e-8)
    m, p = _condition(mean, cov, _x_index(T), given, values)
    torch.testing.assert_close(res.means[0, -1], m, rtol=0, atol=1e-9)
    torch.testing.assert_close(res.covs[0, -1], p, rtol=0, atol=1e-9)
    for t in missing:
        assert res.log_likelihood_increments[0, t].item() == 0.0
        torch.testing.assert_close(res.means[0, t], res.predicted_means[0, t], rtol=0, atol=0)
    assert torch.isfinite(res.means).all() and torch.isfinite(res.covs).all()


def test_gradients_are_finite_with_missing_rows(model_and_data):
    params, y = model_and_data
    a = params.transition.clone().requires_grad_(True)
    p = LGSSMParams(
        a,
        params.transition_cov,
        params.emission,
        params.emission_cov,
        params.initial_mean,
        params.initial_cov,
    )
    y_miss = y.clone()
    y_miss[0, 2] = float("nan")
    kalman_filter(p, y_miss).log_likelihood.sum().backward()
    assert a.grad is not None and torch.isfinite(a.grad).all()


_FIELDS = (
    "means",
    "covs",
    "predicted_means",
    "predicted_covs",
    "log_likelihood_increments",
    "log_likelihood",
)


def test_batch_equals_separate_calls():
    params = _random_model(1)
    y = simulate_lgssm(params, 3, 6, generator=torch.Generator().manual_seed(3))["observation"]
    y[1, 2] = float("nan")
    res = kalman_filter(params, y)
    for b in range(3):
        single = kalman_filter(params, y[b : b + 1])
        for name in _FIELDS:
            got, want = getattr(res, name)[b : b + 1], getattr(single, name)
            torch.testing.assert_close(got, want, rtol=0, atol=1e-12)


def test_covariances_stay_symmetric_positive_definite_on_a_long_run():
    params = lgssm_params(5, stage="online", variant="code", dtype=torch.float64)
    y = simulate_lgssm(params, 2, 300, generator=torch.Generator().manual_seed(0))["observation"]
    res = kalman_filter(params, y)
    torch.testing.assert_close(res.covs, res.covs.transpose(-1, -2), rtol=0, atol=0)
    assert (torch.linalg.eigvalsh(res.covs) > 0).all()
    assert torch.isfinite(res.log_likelihood).all()


def test_computes_in_the_dtype_of_the_observations():
    params64 = _random_model(2)
    params32 = params64.to(dtype=torch.float32)
    y = simulate_lgssm(params64, 2, 5, generator=torch.Generator().manual_seed(0))["observation"]
    res = kalman_filter(params32, y)
    assert res.means.dtype == torch.float64 and res.log_likelihood.dtype == torch.float64
    ref = kalman_filter(params32.to(dtype=torch.float64), y)
    torch.testing.assert_close(res.log_likelihood, ref.log_likelihood, rtol=0, atol=0)


def test_partially_nan_row_raises(model_and_data):
    params, y = model_and_data
    y = y.clone()
    y[0, 2, 1] = float("nan")
    with pytest.raises(ValueError, match=r"observations: .*partially NaN row at \(b, t\) = \[0, 2\]"):
        kalman_filter(params, y)


@pytest.mark.parametrize("value", [float("inf"), float("-inf")])
def test_inf_raises(model_and_data, value):
    params, y = model_and_data
    y = y.clone()
    y[0, 1, 0] = value
    match = r"observations: expected finite values .*got inf at \(b, t\) = \[0, 1\]"
    with pytest.raises(ValueError, match=match):
        kalman_filter(params, y)


def test_bad_shapes_raise(model_and_data):
    params, y = model_and_data
    with pytest.raises(ValueError, match=r"observations: expected shape \(B, T, 2\), got \(4, 2\)"):
        kalman_filter(params, y[0])
    with pytest.raises(ValueError, match=r"observations: expected shape \(B, T, 2\), got \(1, 4, 3\)"):
        kalman_filter(params, torch.zeros(1, 4, 3, dtype=torch.float64))
    with pytest.raises(ValueError, match="observations: expected B >= 1 and T >= 1"):
        kalman_filter(params, torch.zeros(1, 0, 2, dtype=torch.float64))
    with pytest.raises(ValueError, match="params: expected LGSSMParams"):
        kalman_filter("model", y)
