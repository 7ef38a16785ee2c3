# marl-edit train, stage 1 of the shipped editor: it explores where the IDM planner is vulnerable
# without the solvability rules (a parked car may drop inside the AV's stopping distance, an
# edit may leave no safe anchor and its collision counts, a perturbed car may leave the road).
# Stage 2, configs/editor_highway.yaml with init=<this run's editor.pt>, keeps only solvable,
# on-road failures. This stage alone is the editor the package shipped before those rules.
iterations: 80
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
  keep_solvable: false     # an edit may leave the AV no safe anchor
  edits:
    enabled: [0, 1, 2, 3, 4]   # PERTURB, ADD, RECONFIGURE, UNDRIVABLE, TERMINATE
    perturb: {check_road: false}
    undrivable: {av_brake: 0.0}
  reward:
    w_plaus: 0.1           # per edit: 6 plausible edits must not outweigh one collision
    r_ok: 0.1
    r_bad: 0.5
    w_commonsense: 0.5
    w_risk: 1.0
    w_col: 2.0             # the at-fault collision of the final drive: the goal
    col_if_solvable: false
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
