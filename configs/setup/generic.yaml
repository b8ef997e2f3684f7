# @package _global_
# The paper's fully generic NF-DPF: flow dynamics, flow proposal, flow measurement, all
# learned online, the published 50-step pre-training.
defaults:
  - override /pretrain: paper
filter:
  measurement: flow
  proposal: flow
  defensive_fraction: null
  state_scaling: data
online:
  learn: [dynamics, proposal, measurement]
