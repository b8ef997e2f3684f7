# benchmarks/reproduce.py: the paper's tables and figures for many seeds.
defaults:
  - reproduce_schema        # the schema (oldpf_td/experiments/config_schema.py): every key typed, checked at composition
  - filter: nf
  - optimizer: adamw
  - pretrain: paper
  - online: default
  - study: none
  - runtime: default
  - logger: none
  - override hydra/launcher: local   # -m: hydra's joblib launcher, `workers` jobs at once (configs/hydra/launcher/local.yaml)
  - _self_

variant: code                 # code | paper
settings: [lgssm2, lgssm5, lgssm10, tracking]   # also: tracking_known (true measurement form, constants learned), tracking_kinematic (true forms of both models, turn learned; adds ol_dpf_starts), lgssm2_known, lgssm5_known, lgssm10_known (linear Gaussian form, A and C learned)
methods: [pretrained, ol_dpf, oracle]   # also: replay (pre-training goes on online, no ELBO; needs study.replay.weight > 0)
num_seeds: 50                 # seeds first_seed .. first_seed + num_seeds - 1, one vectorised pass
first_seed: 0
steps: 5000
num_particles: 100
setting: null                 # one setting of `settings` alone, its result saved (result_<setting>.pt): a job of the -m sweep
workers: 2                    # -m on this machine: settings run at once (joblib's n_jobs), `runtime.threads` threads each
runtime:
  record_nonfinite: true      # a method stopped by a NaN/inf gets a table row saying where; the others go on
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
  sweep:                      # -m: the tables and figures go here, each job's result into its subdir
    dir: outputs/reproduce/${variant}/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra.job.num}_${setting}
  sweeper:
    params:
      setting: ${longest_first:${settings}}   # one job per setting, the long ones first (oldpf_td.experiments.reproduction)
  callbacks:
    collect:                  # at the end of -m: gather the jobs' results into the sweep folder
      _target_: oldpf_td.experiments.reproduction.CollectResults
