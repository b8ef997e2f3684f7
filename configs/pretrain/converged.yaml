# A pre-training that converges: held-out validation (parameters chosen by it), a cosine
# schedule, adaptive gradient clipping and a guard against blow-ups (oldpf_td.offline_profile).
defaults:
  - paper
  - converged_schema   # its schema (oldpf_td/experiments/config_schema.py), after paper's
  - _self_
profile: converged
objective: likelihood      # each component fitted by teacher-forced maximum likelihood (fast, converges)
epochs: 20
validation_fraction: 0.1   # share of each seed's trajectories held out
validate_every: 20         # optimiser steps between validation passes
min_lr_ratio: 0.05         # the schedule's last learning rate over its first
clip_factor: 3.0           # clip at this multiple of the recent median gradient norm (null: off)
guard_factor: 4.0          # a loss climbing above its lowest by 3x its fall so far restores the best parameters and halves the rate (null: off)
calibrate_inflation: true  # widen the dynamics' noise by the factor of highest evidence on the validation trajectories (the likelihood fit is too sharp for 100 particles; docs/results/report.md); dynamics without a learned diagonal noise (filter.dynamics=known) are left as they are
