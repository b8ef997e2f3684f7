kind: csv
project: oldpf_td
