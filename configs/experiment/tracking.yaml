# Maneuvering-target tracking: a = +5 in pre-training, a = -5 online.
defaults:
  - tracking_schema   # the schema (oldpf_td/config_schema.py): keys and types checked at composition
  - _self_
name: tracking
variant: code   # code: what produced the paper's numbers; paper: its text
lr: 0.005
