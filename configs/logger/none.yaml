kind: none
project: oldpf_td
