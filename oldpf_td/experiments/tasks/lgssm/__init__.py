"""The multivariate linear Gaussian task: its filters (:mod:`.filter_builder`), its references
(:mod:`.references`) and its registration (:mod:`.task`)."""
