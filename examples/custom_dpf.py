"""Compose a custom differentiable particle filter from the library's modules.

Known linear dynamics, a learned conditional-flow proposal and a learned
conditional-flow measurement model, assembled into a filter step
(a ``TensorDictSequential``), learned online with the ELBO on simulated data:

    python examples/custom_dpf.py
"""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictSequential

from oldpf_td import (
    Estimate,
    GaussianPrior,
    Likelihood,
    OnlineELBOLoss,
    ParticleFilter,
    Propose,
    Resampler,
    RollingWindows,
    TransitionDensity,
    Weigh,
    flow_measurement,
    flow_proposal,
    lgssm_params,
    linear_gaussian_dynamics,
    simulate_lgssm,
    with_particles,
)

torch.manual_seed(0)
params = lgssm_params(3, "online", "paper")  # y = 10 x + noise
stream = simulate_lgssm(params, batch_size=4, num_steps=500)  # 4 independent streams
dynamics = linear_gaussian_dynamics(params.transition, params.transition_cov)  # known
proposal = flow_proposal(3, 3, hidden=(32,), num_blocks=2)  # learned
measurement = flow_measurement(3, 3, hidden=(32,), num_blocks=2)  # learned
step = TensorDictSequential(
    Propose(proposal, dynamics),
    TransitionDensity(dynamics),
    Likelihood(measurement),
    Weigh(bootstrap=False),
    Estimate(),
    Resampler("stratified", ess_threshold=0.5),
)
pf = ParticleFilter(step, GaussianPrior(torch.zeros(3), torch.eye(3)), num_particles=100)
loss_fn = OnlineELBOLoss(pf)
optimizer = torch.optim.Adam(pf.parameters(), lr=0.01)
particles = None
for i, window in enumerate(RollingWindows(stream, window_length=10)):
    out = loss_fn(with_particles(window, particles))  # the window holds the cloud it starts from
    optimizer.zero_grad()
    out["loss_elbo"].backward()
    optimizer.step()
    particles = out["particles"]  # carried, detached
    if i % 10 == 0:
        rmse = (out["estimate"] - window["state"]).norm(dim=-1).mean()
        print(f"window {i:3d}  ELBO {out['elbo']:9.2f}  ESS {out['ess_mean']:5.1f}  RMSE {rmse:.3f}")
