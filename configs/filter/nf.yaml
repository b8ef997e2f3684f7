# NF-DPF: flow dynamics, conditional flow proposal, conditional flow measurement.
hidden: [32]
num_blocks: 2
resampler: systematic    # multinomial | systematic | stratified | residual
ess_threshold: 1.0       # resample when ESS < threshold * N (1.0: every step)
soft_alpha: null         # soft resampling: draw from alpha * w + (1 - alpha) / N, weights corrected (null: off)
measurement: flow        # flow (generic) | known (tracking: true form, sensor and gain learned)
