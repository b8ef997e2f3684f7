name: adamw
lr: ${experiment.lr}
weight_decay: 0.01
