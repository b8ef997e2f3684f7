name: adam
lr: ${experiment.lr}
