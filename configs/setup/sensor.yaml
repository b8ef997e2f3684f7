# @package _global_
# What the filter knows of the task is the sensor's physical form
# (RSS and bearing from a sensor at an unknown position with unknown gain; those constants are
# fitted in pre-training and kept online: the sensor does not change). The dynamics are a
# generic flow on fixed physical scales, proposing (bootstrap) with a 10% defensive share drawn from the sensor's
# inverted observation, and the dynamics are what learns online.
filter:
  measurement: known
  proposal: bootstrap
  defensive_fraction: 0.1
  jump: 0.01
  state_scaling: fixed   # the networks see the state on physical scales around the sensor, not the pre-training data's spread, so the mirrored online circle stays in range
online:
  learn: [dynamics]
