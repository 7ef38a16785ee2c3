# marl-edit pretrain plausibility: train the CVAE and the autoregressive plausibility models.
# Data: NGSIM train/ windows (never heldout/); highway-env traffic when no real data exists.
kind: both                # cvae | ar | both
data: commonroad          # commonroad (alias ngsim: NGSIM train/) | highway | file
dataset: null             # NGSIM train dataset folder; null = $MARL_EDIT_CACHE/datasets/ngsim-train
fallback_to_highway: true # no NGSIM data on this machine -> highway-env IDM traffic
data_file: null           # scenario file for data: file
highway_n: 256
highway_seed: 0
max_samples: 0            # 0 = all windows
mirror: true              # train-only augmentation: y -> -y
val_fraction: 0.1         # share of train/ source files kept for the validation NLL
epochs: 30
batch_size: 128
lr: 0.001                 # constant (resume-exact)
grad_clip: 5.0
seed: 0
output: null              # null: $MARL_EDIT_CACHE/plausibility
device: cpu
threads: 1                # torch intra-op threads; 1 is fastest on small shared CPUs
normalizer_bins: 10       # K of the piecewise reward normaliser
progress: true            # tqdm bar and per-epoch lines on stderr
install: false            # true: copy the model files over marl_edit/assets
cvae:
  dim: 64
  heads: 4
  hidden: 256
  z_dim: 16
  min_std: 0.02           # [m] floor of the per-step displacement std
  free_bits: 0.1          # [nats] per latent dimension
  kl_warmup: 5.0          # [epochs] linear KL annealing 0 -> 1
  sample_noise: 0.5       # tau: sampled displacement = mean + tau * sigma * eps
  features: &features
    history_steps: 10
    horizon: 50
    max_agents: 12
    agent_stride: 2
    agent_radius: 60.0
    max_lanes: 12
    lane_points: 10
    lane_back: 10.0
    lane_ahead: 60.0
ar:
  dim: 32
  heads: 4
  hidden: 64
  min_std: 0.02
  max_back_std: 0.3       # [m] cap of the longitudinal std below the mean (backward steps)
  temperature: 1.0
  features: *features
