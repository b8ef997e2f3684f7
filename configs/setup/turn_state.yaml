# @package _global_
# The main job's default, the kinematics known and the turn in the state: the sensor's physical form as in `sensor`, the
# coordinated-turn kinematics with the turn rate carried as part of the state (no network; the
# turn of the target is a state, so a shift of the turn needs no learning) and a learned diagonal
# noise, the part that learns online (with the stop_gradient estimator, its width searched online
# by the evidence: docs/results/report.md, "The width the stream asks for"). 1,000 particles: with 100, a filter re-acquired from one
# inverted reading cannot learn the velocity before the share takes over again
# (docs/results/report.md, "The kinematics known, nothing learned").
filter:
  measurement: known
  dynamics: turn_state
  proposal: bootstrap
  defensive_fraction: 0.1
  jump: 0.01
  state_scaling: fixed
  resampling_gradient: stop_gradient   # the consistent gradient: values' bias keeps the noise from the width the stream's evidence asks for
num_particles: 1000
online:
  learn: [dynamics]
  width_search:                          # and the width itself chosen online by the recent evidence (oldpf_td.addons.inflation.WidthSearch)
    enabled: true
