# Maneuvering-target tracking: a = +5 in pre-training, a = -5 online.
name: tracking
variant: code   # code: what produced the paper's numbers; paper: its text
lr: 0.005
