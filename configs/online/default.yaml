# How the online methods learn, window by window (every method; research switches: study/).
# The group is the run config's `online` section: override as online.window_length=20.
window_length: 10
steps_per_window: 1    # optimiser steps per window (the paper: 1)
grad_clip: null
lr: null                 # learning rate of online learning (null: the pre-training one, as in the paper)
beta2: null              # Adam's second-moment decay online (null: the pre-training one, 0.999)
reset_optimizer: false  # true: a fresh optimiser online; false: carry the pre-training state (the paper's code)
learn: [dynamics, proposal, measurement]   # components updated online (ol_dpf, oracle)
gate:                     # filter with an incumbent; the learning challenger replaces it only on held-out evidence (oldpf_td.addons.gate)
  enabled: false
  threshold: 3.0          # t statistic of the challenger's held-out log-evidence gains that promotes it; minus it resets it
  discount: 0.95          # weight of the earlier windows' gains in the test
  min_windows: 5.0        # effective number of windows the test needs before it decides
  shrink: 0.5             # a member's step scale at a reset is multiplied by this
  grow: 2.0               # and at a promotion by this (at most 1: never longer than the optimiser's step)
width_search:             # choose the dynamics noise's width online by the recent evidence (oldpf_td.addons.inflation.WidthSearch)
  enabled: false
  steps: [0.5, 2.0]       # multipliers of the width tried at each search (1 always)
  every: 50               # windows between searches
  history: 25             # past windows filtered again at each search
oracle_learn: null      # components the oracle updates online instead (null: learn)
labels:                   # method semi: which steps of the stream carry their true state (one rule)
  every: null             # every k-th step
  fraction: null          # each step with probability p (seeded by seed)
  burst: null             # [length, period]: length steps at the end of every period
  weight: 1.0             # a label scores as an observation of the state with std (one-step increment scale) / sqrt(weight)
  scale: per_coordinate  # per_coordinate: each coordinate's one-step increment std (units-free); shared: their RMS, the Euclidean error
  score: gaussian         # gaussian; robust: pseudo-Huber, Gaussian near the label and linear far (bounded gradient: no blow-up from a far-off filter, weaker labels)
  assimilate: false       # true: a labelled step also conditions the particle cloud on its label (the cloud is reset there)
