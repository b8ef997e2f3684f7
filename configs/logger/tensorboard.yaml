kind: tensorboard
project: oldpf_td
