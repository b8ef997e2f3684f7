# Research switches, all off: the studies in docs/results/report.md turn them on.
# The group is the run config's `study` section: override as study.anchor_rate=0.01.
anchor_rate: 0.0          # ol_dpf, oracle: after each optimiser step, pull every learned parameter this fraction back to its pre-trained value
replay:                   # rehearsal of the labelled pre-training set during online learning (oldpf_td.addons.replay)
  weight: 0.0             # ol_dpf, oracle: add weight x its supervised loss on fresh pre-training trajectories to each online step (0: off); method replay: that loss alone
  batch_size: 1           # trajectories per seed per online step
  length: null            # steps of each replayed slice (null: whole trajectories, as in pre-training)
obs_norm: false           # true: map each stream's observations onto the pre-training statistics, causally (lgssm only; all methods)
turn_starts: [-7.5, -2.5, 2.5, 7.5]   # ol_dpf_starts (tracking, filter.dynamics=known): turn constants started beside the pre-trained one
start_forget: 0.9        # ol_dpf_starts: discount per window of the ELBO that picks the candidate followed
