# Multivariate linear Gaussian state-space model.
defaults:
  - lgssm_schema   # the schema (oldpf_td/experiments/config_schema.py): keys and types checked at composition
  - _self_
name: lgssm
d: 2
variant: code   # code: only theta1 shifts; paper: theta2 0.5 I -> 10 I as well
lr: 0.002
