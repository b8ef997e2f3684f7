# The main job: pre-train on the tracking task, then run the three methods online.
defaults:
  - experiment: tracking
  - filter: nf
  - optimizer: adamw
  - pretrain: converged
  - logger: wandb
  - _self_
  - setup: sensor        # what the filter knows of the task: sensor (the default) | generic (the paper's NF-DPF); after _self_, so it sets its keys

seed: 0
seeds: null           # a list of seeds runs one independent filter per seed in one vectorised pass
steps: 5000            # online stream length
methods: [pretrained, ol_dpf, oracle]   # also: semi (ELBO plus sparse labels, see labels), ol_dpf_starts (tracking, filter.dynamics=known), replay (pre-training goes on online, no ELBO; needs replay.weight > 0)
device: cpu
num_particles: 100
window_length: 10
steps_per_window: 1    # optimiser steps per window (the paper: 1)
grad_clip: null
record_nonfinite: false  # true: a method stopped by a NaN/inf is recorded and the other methods still run
online_lr: null          # learning rate of online learning (null: the pre-training one, as in the paper)
online_beta2: null       # Adam's second-moment decay online (null: the pre-training one, 0.999)
anchor_rate: 0.0          # ol_dpf, oracle: after each optimiser step, pull every learned parameter this fraction back to its pre-trained value
replay:                   # rehearsal of the labelled pre-training set during online learning (oldpf_td.replay)
  weight: 0.0             # ol_dpf, oracle: add weight x its supervised loss on fresh pre-training trajectories to each online step (0: off); method replay: that loss alone
  batch_size: 1           # trajectories per seed per online step
  length: null            # steps of each replayed slice (null: whole trajectories, as in pre-training)
labels:                   # method semi: which steps of the stream carry their true state (one rule)
  every: null             # every k-th step
  fraction: null          # each step with probability p (seeded by seed)
  burst: null             # [length, period]: length steps at the end of every period
  weight: 1.0             # a label scores as an observation of the state with std (one-step increment scale) / sqrt(weight)
online_learn: [dynamics, proposal, measurement]   # components updated online (ol_dpf, oracle)
oracle_learn: null      # components the oracle updates online instead (null: online_learn)
turn_starts: [-7.5, -2.5, 2.5, 7.5]   # ol_dpf_starts (filter.dynamics=known): turn constants started beside the pre-trained one
start_forget: 0.9        # ol_dpf_starts: discount per window of the ELBO that picks the candidate followed
progress: true
reset_optimizer: false  # true: a fresh optimiser online; false: carry the pre-training state (the paper's code)
checkpoint_dir: null    # a folder: checkpoint each method every checkpoint_every windows, and save the pre-trained filter (pretraining.pt)
checkpoint_every: 50
resume: false           # continue each method from its checkpoint in checkpoint_dir, from the pre-trained filter saved there (not trained again)
threads: 1             # torch CPU threads (tiny tensors: one thread is fastest)
flush_denormal: true   # flush subnormal floats to zero (their slow CPU path; oldpf_td.runtime)

baselines:               # rows printed beside the methods, on the same streams (oldpf_td.baselines)
  references:            # tracking: bootstrap filters with the true online model; lgssm: the Kalman filter
    - {particles: 100, noise_inflation: 100.0}
    - {particles: 10000, noise_inflation: 10.0}

hydra:
  job:
    chdir: false
  run:
    dir: outputs/${experiment.name}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/${experiment.name}/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
