# NF-DPF: flow dynamics, conditional flow proposal, conditional flow measurement.
hidden: [32]
num_blocks: 2
dynamics_linear_init: identity  # identity | zero: the starting linear part of the generic dynamics' mean network
proposal: flow           # flow (the learned conditional flow proposal) | bootstrap (the dynamics propose, no proposal network) | linearised (tracking, with dynamics=turn_state: one extended-Kalman update a particle)
resampler: systematic    # multinomial | systematic | stratified | residual | ot (entropy-regularised optimal transport: differentiable, biased, O(N^2) a Sinkhorn iteration; docs/resampling.md)
ess_threshold: 1.0       # resample when ESS < threshold * N (1.0: every step, the paper's setting; the library's default is 0.5)
soft_alpha: null         # soft resampling: draw from alpha * w + (1 - alpha) / N, weights corrected (null: off)
ot_epsilon: 0.5          # resampler=ot: the entropic regularisation, in units of the scaled cost (smaller: less bias, more iterations; docs/resampling.md)
ot_tolerance: 0.001      # resampler=ot: Sinkhorn stops when each row's column marginal is this close to uniform (total variation)
ot_max_iterations: 100   # resampler=ot: the cap on Sinkhorn iterations (a warning when a row has not converged by then)
ot_scaling: std          # resampler=ot: the cost |x_i - x_j|^2 / s^2 with s the cloud's weighted std (std) | its diameter (diameter) | 1 (none) | each coordinate by its unweighted std (per_coordinate)
ot_gradient: autograd    # resampler=ot: autograd (through the Sinkhorn iterations) | implicit (implicit differentiation at convergence, less memory)
resampling_gradient: values  # ol_dpf's ELBO gradient: values (through resampled values, the paper) | score (plus a score-function term for the ancestor draws; needs resampler=multinomial) | stop_gradient (Scibior and Wood) | marginal (Poyiadjis et al., O(N^2) a step, truncated at the window) | recursive (marginal with d log W / d theta carried across windows: the whole history's score) | paris (the same score by PaRIS online smoothing, K backward draws a particle)
score_baseline: none     # score term baseline: none | leave_one_out (the member's other streams)
score_horizon: null      # later steps in the score term's reward (null: the rest of the window)
backward_draws: null     # resampling_gradient=paris: K backward draws per particle and step (null: 2)
measurement: flow        # flow (generic) | known (tracking: true form, sensor and gain learned; lgssm: needs dynamics=known)
dynamics: flow           # flow (generic) | invariant (tracking: the generic flow, translation-invariant: the networks see the velocity and turn rate, the position moves by the learned increment) | kinematic (tracking: the generic flow around the coordinated-turn kinematics, the learned mean a correction) | turn_state (tracking: the coordinated-turn kinematics with the turn rate in the state, no network, a learned diagonal noise) | known, with measurement=known (tracking: the true models, only the turn constant learned, bootstrap; lgssm: the linear Gaussian form, A and C learned, locally optimal proposal)
noise_inflation: 100.0   # dynamics=known: factor on the process noise the filter assumes (about 100 with N = 100)
defensive_fraction: null # tracking: share of particles from a defensive proposal (the sensor inverted with measurement=known, else a broad density), weighted by the mixture (null: off)
jump: 0.01               # with defensive_fraction: per-step probability of a re-draw from the broad birth density in the model the filter targets
state_scaling: data      # tracking networks' state scaling: data (pre-training mean and spread) | fixed (physical scales, shift-free)
compile_step: false      # true: each filter step through torch.compile (the same random draws, numbers equal to float tolerance, not to the bit; compiles for a while at the first window of each shape; pays for the flow filters at few streams: docs/speed.md)
compile_unroll: 1        # with compile_step: filter steps per compiled call, unrolled into one graph (more: less call overhead at few streams, longer compiling)
