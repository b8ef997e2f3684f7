# Rows printed beside the methods, on the same streams (oldpf_td.experiments.baselines).
references:            # tracking: bootstrap filters with the true online model; lgssm: the Kalman filter
  - {particles: 100, noise_inflation: 100.0}
  - {particles: 10000, noise_inflation: 10.0}
