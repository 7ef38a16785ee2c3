# CI budget (seconds) of marl-edit pretrain planner-il: behaviour cloning of the AV's future (the `il` planner).
# Data: NGSIM train/ windows (never heldout/); heldout/ only for the final ADE/FDE.
# highway-env traffic when no NGSIM data exists. ~10 s per epoch on one CPU thread.
data: commonroad          # commonroad (alias ngsim) | highway
dataset: null             # NGSIM train dataset folder; null = $MARL_EDIT_CACHE/datasets/ngsim-train
fallback_to_highway: true
highway_n: 3
highway_seed: 0
highway_eval_n: 1
highway_eval_seed: 1000003
max_windows: 16            # a seeded subset
max_eval_windows: 16       # the first 16
epochs: 2
batch_size: 8
eval_batch_size: 128
lr: 0.001                 # head: start of the cosine schedule
lr_min: 0.00005
lr_schedule_epochs: 2     # cosine length (0 = constant lr); not tied to epochs: resume-exact
encoder_lr_scale: 0.3     # encoder fine-tuned at 0.3 lr (0 = frozen)
grad_clip: 5.0
huber_delta: 1.0          # [m]
min_future: 15            # samples need >= 15 of the 30 future steps valid
history_dropout: 0.3      # past-motion dropout probability
perturb_prob: 0.5         # synthesised-recovery probability
max_lateral: 1.0          # [m]
max_yaw: 0.1              # [rad]
recover_steps: 15         # 1.5 s back to the log
encoder_path: null        # null: the shipped marl_edit/assets/vectornet_forecast.pt
seed: 0
output: null              # null: $MARL_EDIT_CACHE/planner-il
device: cpu
threads: 1
progress: true
install: false
planner:
  horizon: 30             # 3 s at 10 Hz
  history: 11             # 1 s of history, now included
  hidden: 128
  dt: 0.1                 # [s]
  replan_every: 5         # closed loop: replan every 0.5 s
  lookahead: 8            # pure-pursuit lookahead [steps]
  min_lookahead: 1.0      # [m]
  tau: 0.5                # [s]
  tau_speed: 0.3          # [s]
  tau_heading: 0.3        # [s]
  max_accel: 4.0          # [m/s^2]
  max_brake: 8.0          # [m/s^2]
