# marl-edit pretrain forecast: pretrain the VectorNet encoder on multi-modal motion forecasting.
# Data: NGSIM train/ windows (never heldout/); heldout/ only for the final minADE/minFDE.
# highway-env traffic when no NGSIM data exists.
data: commonroad          # commonroad (alias ngsim) | highway
dataset: null             # NGSIM train dataset folder; null = $MARL_EDIT_CACHE/datasets/ngsim-train
fallback_to_highway: true
highway_n: 256
highway_seed: 0
highway_eval_n: 64
highway_eval_seed: 1000003
max_windows: 0            # 0 = all train windows
max_eval_windows: 0       # 0 = all heldout windows
epochs: 16                # ~25 s each on one CPU thread (3498 NGSIM windows)
batch_size: 64
eval_batch_size: 128
lr: 0.001                 # start of the cosine schedule
lr_min: 0.0001            # its end
lr_schedule_epochs: 16    # cosine length (0 = constant lr); not tied to epochs: resume-exact
grad_clip: 5.0
seed: 0
output: null              # null: $MARL_EDIT_CACHE/forecast
device: cpu
threads: 1
progress: true
encoder:
  hidden: 64
  subgraph_layers: 3
  global_layers: 1
  heads: 4
  ffn: 128
  polylines:
    agent_window: history # history (no future leak) | full
    scale: 0.02           # [1/m]
    speed_scale: 30.0     # [m/s]
    size_scale: 10.0      # [m]
    time_scale: 5.0       # [s]
    dt: 0.1               # [s]
    lane_stride: 4        # centreline points per lane vector (NGSIM points are ~4.4 m apart)
forecast:
  modes: 6
  horizon: 50             # 5 s at 10 Hz
  hidden: 128
  min_future: 25          # targets need >= half the horizon valid
  w_cls: 1.0
  huber_delta: 1.0        # [m]
  residual: true          # modes are offsets from constant velocity
  dt: 0.1
