# @package _global_
# The main job's default, the kinematics known and the turn in the state: the sensor's physical form as in `sensor`, the
# coordinated-turn kinematics with the turn rate carried as part of the state (no network; the
# turn of the target is a state, so a shift of the turn needs no learning) and a learned diagonal
# noise, the part that learns online. 1,000 particles: with 100, a filter re-acquired from one
# inverted reading cannot learn the velocity before the share takes over again
# (docs/results/report.md, "The kinematics known, nothing learned").
filter:
  measurement: known
  dynamics: turn_state
  proposal: bootstrap
  defensive_fraction: 0.1
  jump: 0.01
  state_scaling: fixed
online_learn: [dynamics]
num_particles: 1000
