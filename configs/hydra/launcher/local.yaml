# benchmarks/reproduce.py -m on one machine: hydra's joblib launcher (the `sweeps` extra), as many
# jobs at once as the `workers` key says. A file of its own, so that the cluster form
# (hydra/launcher=submitit_slurm) replaces it whole and gets no n_jobs key.
defaults:
  - joblib
n_jobs: ${workers}
