# The published protocol: one epoch of 50 steps with batch 10, the last parameters kept.
defaults:
  - paper_schema   # the schema (oldpf_td/experiments/config_schema.py): keys and types checked at composition
  - _self_
profile: paper
trajectories: 500
length: 50
epochs: 1
batch_size: 10
keep_best: false     # true: end each seed at its lowest-loss parameters (did not help tracking)
stage: pretrain      # which model simulates the pre-training set: pretrain (the protocol) | online (a control without shift)
learn: null          # components pre-training updates (null: dynamics, proposal, measurement)
chunk_size: null     # trajectories per member per backward pass (memory: many seeds at once)
objective: filter    # filter: the filtering error of the weighted mean (the paper) | likelihood: each component's teacher-forced likelihood
calibrate_inflation: false   # true: after pre-training, widen the dynamics' noise by the factor of highest held-out evidence (needs pretrain=converged's validation set; oldpf_td.addons.inflation)
inflation_factors: [1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0]   # the candidates calibrate_inflation tries
