# marl-edit cotrain: co-train the shipped editor and the shipped `ppo` planner on the highway pool.
# Budget: about 12-15 minutes on 2 shared CPU cores (one thread); at most 25.
rounds: 8
editor_iterations: 2       # K_e: editor PPO iterations per round (planner frozen)
planner_iterations: 20     # K_p: planner PPO iterations per round (editor frozen)
seed: 0
planner: ppo               # the shipped planner weights (or a planner_ppo.pt file)
editor: default            # the shipped editor (trained against idm on this pool)
heldout_episodes: 128      # the held-out adversarial suite (initial editor, seed below)
heldout_seed: 900000
heldout_pool_seed: 1000   # the suite edits other base scenes than the training pool (pool_seed 0)
normal_episodes: 1024      # measured: highway-v0 reset states (seeds 50000..), reactive IDM traffic (256: +-1 collision is 4.5 %)
normal_seed: 50000
normal_horizon: 400        # 40 s: highway-v0's episode, the planner's pretraining setting
base_share: 0.5            # half of the rows added to the planner's buffer are unedited pool rows
normal_share: 0.85         # of the planner's drives in its pretraining setting (0.75: 22 -> 27 / 256 normal collisions; 0.5: +27 %)
normal_pool_size: 256      # its highway-v0 reset states (seeds 100000.., as pretrain planner-ppo)
buffer_capacity: 2048
planner_num_envs: 64
output: null               # null: $MARL_EDIT_CACHE/train/cotrain
device: cpu
threads: 1
progress: true
env:
  pool: highway
  pool_size: 64
  pool_seed: 0
  num_envs: 64
  max_edits: 6
  seed: 0
  edits:
    enabled: [0, 1, 2, 3, 4]
  reward:
    w_plaus: 0.1
    r_ok: 0.1
    r_bad: 0.5
    w_commonsense: 0.5
    w_risk: 1.0
    w_col: 2.0
editor_ppo:
  num_steps_per_env: 8
  num_learning_epochs: 4
  num_mini_batches: 4
  learning_rate: 0.0003
  gamma: 1.0
policy:
  encoder: {hidden: 64, subgraph_layers: 3, global_layers: 1, heads: 4, ffn: 128}
  encoder_path: default
  hidden_dims: [128]
  init_std: 0.5
planner_ppo:
  num_steps_per_env: 16    # decisions (1 s each) per env per iteration
  num_learning_epochs: 5
  num_mini_batches: 4
  learning_rate: 0.0001   # adaptive (KL 0.01) from here; the critic starts fresh
  entropy_coef: 0.005
  gamma: 0.95
recording:
  mode: collisions         # editor episodes of the last round
