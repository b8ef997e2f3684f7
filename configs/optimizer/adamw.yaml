defaults:
  - adamw_schema   # the schema (oldpf_td/config_schema.py): keys and types checked at composition
  - _self_
name: adamw
lr: ${experiment.lr}
weight_decay: 0.01
