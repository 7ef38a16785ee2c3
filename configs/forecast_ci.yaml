# CI budget (< 20 s) of marl-edit pretrain forecast: pretrain the VectorNet encoder on multi-modal motion forecasting.
# Data: NGSIM train/ windows (never heldout/); heldout/ only for the final minADE/minFDE.
# highway-env traffic when no NGSIM data exists.
data: highway             # commonroad (alias ngsim) | highway
dataset: null             # NGSIM train dataset folder; null = $MARL_EDIT_CACHE/datasets/ngsim-train
fallback_to_highway: true
highway_n: 3
highway_seed: 0
highway_eval_n: 1
highway_eval_seed: 1000003
max_windows: 0            # 0 = all train windows
max_eval_windows: 0       # 0 = all heldout windows
epochs: 2
batch_size: 2
eval_batch_size: 128
lr: 0.001                 # start of the cosine schedule
lr_min: 0.0001            # its end
lr_schedule_epochs: 2     # cosine length (0 = constant lr); not tied to epochs: resume-exact
grad_clip: 5.0
seed: 0
output: null              # null: $MARL_EDIT_CACHE/forecast
device: cpu
threads: 1
progress: true
encoder:
  hidden: 16
  subgraph_layers: 2
  global_layers: 1
  heads: 4
  ffn: 32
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
  hidden: 32
  min_future: 25          # targets need >= half the horizon valid
  w_cls: 1.0
  huber_delta: 1.0        # [m]
  residual: true          # modes are offsets from constant velocity
  dt: 0.1
