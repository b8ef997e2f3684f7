# Maneuvering-target tracking: a = +5 in pre-training, a = -5 online (the paper's shift).
defaults:
  - tracking_schema   # the schema (oldpf_td/experiments/config_schema.py): keys and types checked at composition
  - _self_
name: tracking
variant: code   # code: what produced the paper's numbers; paper: its text
lr: 0.005
pretrain_turn: 5.0    # the manoeuvre a of the pre-training trajectories (> 0: counter-clockwise)
online_turn: -5.0     # a of the online stream: the distribution shift (set it to pretrain_turn for none)
