"""The maneuvering-target tracking task: its simulator (:mod:`.simulator`), its models
(:mod:`.models`: the true dynamics and sensor, the proposals that invert the sensor), its filters
(:mod:`.filter_builder`), its references (:mod:`.references`) and its registration (:mod:`.task`)."""
