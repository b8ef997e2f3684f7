# The main job: pre-train on the tracking task, then run the methods online.
# Each group is a folder here and a section of the config: online/ (how methods learn:
# online.window_length=20), study/ (research switches), runtime/ (device, threads, checkpoints:
# runtime.threads=2), baselines/ (rows beside the methods).
defaults:
  - online_schema        # the schema (oldpf_td/experiments/config_schema.py): every key typed, checked at composition
  - experiment: tracking
  - filter: nf
  - optimizer: adamw
  - pretrain: converged
  - online: default
  - study: none
  - runtime: default
  - baselines: default
  - logger: wandb
  - _self_
  - setup: turn_state    # what the filter knows of the task: turn_state (the default: the sensor's form and the kinematics known, the turn in the state, N = 1,000) | sensor (the sensor's form, generic flow dynamics) | generic (the paper's NF-DPF); after _self_, so it sets its keys

seed: 0
seeds: null           # a list of seeds runs one independent filter per seed in one vectorised pass
steps: 5000            # online stream length
methods: [pretrained, ol_dpf, oracle]   # also: semi (ELBO plus sparse labels, see online.labels), ol_dpf_starts (tracking, filter.dynamics=known), replay (pre-training goes on online, no ELBO; needs study.replay.weight > 0)
num_particles: 100

hydra:
  job:
    chdir: false
  run:
    dir: outputs/${experiment.name}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/${experiment.name}/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
