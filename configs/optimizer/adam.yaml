defaults:
  - adam_schema   # the schema (oldpf_td/experiments/config_schema.py): keys and types checked at composition
  - _self_
name: adam
lr: ${experiment.lr}
fused: false        # true: torch's fused step, one kernel (faster; equal to float tolerance, not to the bit)
