# Where and how a run executes: device, threads, progress, checkpoints.
# The group is the run config's `runtime` section: override as runtime.threads=2.
device: cpu
threads: 1             # torch CPU threads (tiny tensors: one thread is fastest)
flush_denormal: true   # flush subnormal floats to zero (their slow CPU path; oldpf_td.runtime)
network_kernels: reference  # reference (layer by layer, the committed results to the bit) | fast (hand-written MLP passes, equal to float tolerance; oldpf_td.modules.mlp_kernels)
progress: true
draw_seed: null         # seed of the online filters' random draws (null: the first seed + 1); the same for every method, so they share draws
record_nonfinite: false  # true: a method stopped by a NaN/inf is recorded and the other methods still run
checkpoint_dir: null    # a folder: checkpoint each method every checkpoint_every windows, and save the pre-trained filter (pretraining.pt)
checkpoint_every: 50
resume: false           # continue each method from its checkpoint in checkpoint_dir, from the pre-trained filter saved there (not trained again)
