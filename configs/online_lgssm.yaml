# The linear Gaussian experiment (choose d with experiment.d=2|5|10). Groups as in online_tracking.yaml.
defaults:
  - online_schema        # the schema (oldpf_td/experiments/config_schema.py): every key typed, checked at composition
  - experiment: lgssm
  - filter: nf
  - optimizer: adamw
  - pretrain: paper
  - online: default
  - study: none
  - runtime: default
  - baselines: default
  - logger: wandb
  - _self_

seed: 0
seeds: null           # a list of seeds runs one independent filter per seed in one vectorised pass
steps: 5000            # online stream length
methods: [pretrained, ol_dpf, oracle]   # also: semi (ELBO plus sparse labels, see online.labels), replay (pre-training goes on online, no ELBO; needs study.replay.weight > 0)
num_particles: 100

hydra:
  job:
    chdir: false
  run:
    dir: outputs/${experiment.name}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: multirun/${experiment.name}/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}
