# benchmarks/reproduce.py: the paper's tables and figures for many seeds.
defaults:
  - filter: nf
  - optimizer: adamw
  - pretrain: paper
  - logger: none
  - _self_

variant: code                 # code | paper
settings: [lgssm2, lgssm5, lgssm10, tracking]   # also: tracking_known (true measurement form, constants learned), tracking_kinematic (true forms of both models, turn learned; adds ol_dpf_starts), lgssm2_known, lgssm5_known, lgssm10_known (linear Gaussian form, A and C learned)
methods: [pretrained, ol_dpf, oracle]   # also: replay (pre-training goes on online, no ELBO; needs replay.weight > 0)
num_seeds: 50                 # seeds first_seed .. first_seed + num_seeds - 1, one vectorised pass
first_seed: 0
steps: 5000
device: cpu
num_particles: 100
window_length: 10
steps_per_window: 1
grad_clip: null
record_nonfinite: true        # a method stopped by a NaN/inf gets a table row saying where; the others go on
online_lr: null          # learning rate of online learning (null: the pre-training one, as in the paper)
online_beta2: null       # Adam's second-moment decay online (null: the pre-training one, 0.999)
anchor_rate: 0.0          # ol_dpf, oracle: after each optimiser step, pull every learned parameter this fraction back to its pre-trained value
replay:                   # rehearsal of the labelled pre-training set during online learning (oldpf_td.replay)
  weight: 0.0             # ol_dpf, oracle: add weight x its supervised loss on fresh pre-training trajectories to each online step (0: off); method replay: that loss alone
  batch_size: 1           # trajectories per seed per online step
  length: null            # steps of each replayed slice (null: whole trajectories, as in pre-training)
online_obs_norm: false   # true: map each stream's observations onto the pre-training statistics, causally (lgssm settings only; all methods)
online_learn: [dynamics, proposal, measurement]
oracle_learn: null       # components the oracle updates online instead (null: online_learn)
turn_starts: [-7.5, -2.5, 2.5, 7.5]   # ol_dpf_starts (filter.dynamics=known): turn constants started beside the pre-trained one
start_forget: 0.9        # ol_dpf_starts: discount per window of the ELBO that picks the candidate followed
workers: 2                    # settings run in parallel processes, one thread each
threads: 1
flush_denormal: true          # flush subnormal floats to zero in each worker (oldpf_td.runtime)
progress: false
seed: 0                       # unused when seeds are set; kept for the shared experiment code
seeds: null
pretrain:
  chunk_size: 2               # trajectories per member per backward pass (memory: 50 seeds at once)
reference:
  particles: 10000            # bootstrap filter with the true tracking model
  noise_inflation:             # process-noise factor per variant, converged per docs/results/reference_convergence.md
    code: 10.0
    paper: 1.0
optimizer:
  lr: 0.002                   # replaced per setting (0.002 LGSSM, 0.005 tracking)
experiment: {}

hydra:
  job:
    chdir: false
  run:
    dir: outputs/reproduce/${variant}/${now:%Y-%m-%d_%H-%M-%S}
