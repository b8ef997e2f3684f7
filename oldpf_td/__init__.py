"""oldpf_td: online-learning differentiable particle filters as TorchRL/tensordict components.

The names a user needs are importable from the package itself; a custom filter takes a handful
of imports (see ``examples/custom_dpf.py``):

>>> import torch
>>> from oldpf_td import OnlineELBOLoss, RollingWindows, build_filter
>>> from oldpf_td import lgssm_params, known_linear_gaussian, simulate_lgssm
>>> params = lgssm_params(2, "online", "paper")
>>> dynamics, measurement, prior = known_linear_gaussian(params)
>>> pf = build_filter(dynamics=dynamics, measurement=measurement, prior=prior, num_particles=50)
>>> stream = simulate_lgssm(params, batch_size=3, num_steps=20)
>>> out = OnlineELBOLoss(pf)(next(iter(RollingWindows(stream, window_length=10))))
>>> out["estimate"].shape
torch.Size([3, 10, 2])
"""

from __future__ import annotations

from oldpf_td._exports import lazy_exports

__version__ = "0.1.0"

_MODULES = "oldpf_td.modules"
_EXPORTS = {
    # the filter and its step's parts
    **dict.fromkeys(
        ["GenericStepWarning", "ParticleFilter", "build_filter", "drawing_from"], f"{_MODULES}.filter"
    ),
    **dict.fromkeys(["particles_at", "with_particles"], f"{_MODULES}.particle_state"),
    **dict.fromkeys(
        ["Estimate", "Likelihood", "Propose", "TransitionDensity", "Weigh"], f"{_MODULES}.components"
    ),
    **dict.fromkeys(["Resampler", "register_resampler", "resampler_names"], f"{_MODULES}.resampling"),
    "resampling_gradient_mode": f"{_MODULES}.gradients",
    **dict.fromkeys(["OTOptions", "transport_cloud"], f"{_MODULES}.transport"),
    # models
    **dict.fromkeys(["GaussianPrior", "UniformBoxPrior"], f"{_MODULES}.priors"),
    **dict.fromkeys(["FlowDynamics", "TranslationInvariantDynamics"], f"{_MODULES}.dynamics"),
    "FlowProposal": f"{_MODULES}.proposals",
    "LinearisedGaussianProposal": f"{_MODULES}.linearised",
    **dict.fromkeys(["FlowMeasurement", "GaussianMeasurement"], f"{_MODULES}.measurement"),
    **dict.fromkeys(["flow_dynamics", "flow_measurement", "flow_proposal", "nf_dpf"], f"{_MODULES}.nfdpf"),
    **dict.fromkeys(
        ["LGSSMParams", "known_linear_gaussian", "linear_gaussian_dynamics", "linear_gaussian_measurement"],
        f"{_MODULES}.linear_gaussian",
    ),
    **dict.fromkeys(["Flow", "realnvp"], f"{_MODULES}.flows"),
    **dict.fromkeys(["DiagonalGaussianNoise", "FullGaussianNoise"], f"{_MODULES}.noise"),
    **dict.fromkeys(["network_kernels", "set_network_kernels"], f"{_MODULES}.mlp_kernels"),
    **dict.fromkeys(["LinearMap", "ResidualMLP"], f"{_MODULES}.maps"),
    **dict.fromkeys(["MixtureProposal", "RobustTransition", "defend"], f"{_MODULES}.defensive"),
    **dict.fromkeys(
        [
            "VolatilityDynamics",
            "VolatilityReturns",
            "simulate_volatility",
            "theta_to_unconstrained",
            "unconstrained_to_theta",
            "volatility_log_likelihood",
        ],
        f"{_MODULES}.volatility",
    ),
    # objectives
    **dict.fromkeys(
        ["ComponentLikelihoodLoss", "OnlineELBOLoss", "SemiSupervisedLoss", "SupervisedLoss"],
        "oldpf_td.objectives",
    ),
    **dict.fromkeys(["Method", "get_method", "method_names", "register_method"], "oldpf_td.methods"),
    **dict.fromkeys(["label_mask", "with_labels"], "oldpf_td.data.labels"),
    # data
    **dict.fromkeys(["RollingWindows", "as_stream", "load_stream", "save_stream"], "oldpf_td.data.windows"),
    **dict.fromkeys(["lgssm_params", "simulate_lgssm"], "oldpf_td.data.lgssm"),
    "kalman_filter": "oldpf_td.data.kalman",
    "point_mass_log_likelihood": "oldpf_td.data.point_mass",
    # online learning and its surroundings
    **dict.fromkeys(
        ["AfterEachStep", "LearningOptions", "OnlineLearner", "OnlineResult", "Recording", "scheduler_steps"],
        "oldpf_td.online",
    ),
    **dict.fromkeys(["decreasing_step", "make_optimizer"], "oldpf_td.optim"),
    "pretrain": "oldpf_td.offline",
    **dict.fromkeys(["ParticleFilterPolicy", "StreamEnv"], "oldpf_td.envs"),
    "make_logger": "oldpf_td.loggers",
}

__getattr__, __dir__, __all__ = lazy_exports(__name__, _EXPORTS)
