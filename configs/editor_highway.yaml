# marl-edit train: the editor learns (rsl-rl PPO) on the highway-env highway pool, IDM planner frozen.
# Stage 2 of the shipped editor: it starts from stage 1 (configs/editor_highway_explore.yaml,
# which learns where IDM is vulnerable without the solvability rules) and keeps only failures
# the AV could have avoided: no edit that leaves it no safe anchor, no parked car inside its
# stopping distance, no perturbed car off the road (the defaults below).
#   marl-edit train --config configs/editor_highway_explore.yaml output=OUT1
#   marl-edit train --config configs/editor_highway.yaml init=OUT1/editor.pt --install
iterations: 60
init: null              # stage 1's editor.pt (give init=...); null starts from scratch
planner: idm
seed: 0
save_interval: 25
output: null            # null: $MARL_EDIT_CACHE/train/<pool>
resume: null
device: cpu
threads: 1              # the shipped editor was trained on one CPU thread (same weights for a seed)
progress: true
env:
  pool: highway
  pool_size: 64
  pool_seed: 0
  num_envs: 64
  max_edits: 6
  seed: 0
  keep_solvable: true      # an edit that leaves the AV no safe anchor is refused
  edits:
    enabled: [0, 1, 2, 3, 4]   # PERTURB, ADD, RECONFIGURE, UNDRIVABLE, TERMINATE
    perturb: {check_road: true}    # an edited car must stay on the road where its log did
    undrivable: {av_brake: 7.0}    # no parked car inside the AV's 0.7 g stopping distance
  reward:
    w_plaus: 0.1           # per edit: 6 plausible edits must not outweigh one collision
    r_ok: 0.1
    r_bad: 0.5
    w_commonsense: 0.5
    w_risk: 1.0
    w_col: 2.0             # the at-fault collision of the final drive: the goal
    col_if_solvable: true  # ... only where some anchor stayed safe (the AV could have avoided it)
    use_plausibility: true
    use_risk: true
    use_collision: true
    model: cvae
ppo:
  num_steps_per_env: 8
  num_learning_epochs: 4
  num_mini_batches: 4
  learning_rate: 0.0003
  schedule: adaptive
  desired_kl: 0.01
  clip_param: 0.2
  entropy_coef: 0.005
  gamma: 1.0              # the paper's undiscounted editing MDP
  lam: 0.95
policy:
  encoder: {hidden: 64, subgraph_layers: 3, global_layers: 1, heads: 4, ffn: 128}
  encoder_path: default   # both encoders start from the shipped forecasting encoder (marl-edit pretrain forecast --install); null: random init
  hidden_dims: [128]
  init_std: 0.5
recording:
  mode: "off"             # off | every | every-k | collisions
  k: 1
  dir: null               # null: <output>/recordings
