kind: wandb
project: oldpf_td
