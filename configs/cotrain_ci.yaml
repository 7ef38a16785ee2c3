# marl-edit cotrain, tiny: the whole co-training loop end to end in seconds (CI, smoke tests).
rounds: 2
editor_iterations: 1
planner_iterations: 1
seed: 0
planner: ppo
editor: default           # the shipped editor (its policy architecture below)
heldout_episodes: 8
heldout_seed: 900000
normal_episodes: 4
normal_seed: 50000
normal_horizon: 20
base_share: 0.5
normal_share: 0.25        # 2 of the 8 planner drives in normal traffic
normal_pool_size: 2
buffer_capacity: 64
planner_num_envs: 8
threads: 1
progress: false
env:
  pool: highway
  pool_size: 64           # the shipped editor's pool (cached)
  pool_seed: 0
  num_envs: 8
  max_edits: 3
editor_ppo:
  num_steps_per_env: 3
  num_learning_epochs: 1
  num_mini_batches: 2
planner_ppo:
  num_steps_per_env: 4
  num_learning_epochs: 1
  num_mini_batches: 2
  learning_rate: 0.0001
  gamma: 0.95
recording:
  mode: collisions
