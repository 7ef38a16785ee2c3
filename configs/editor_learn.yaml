# marl-edit train, the CI learning test: a short run that must beat a random editor's risk reward
iterations: 30
planner: idm
seed: 0
save_interval: 100
progress: false
env:
  pool: highway
  pool_size: 8
  num_envs: 16
  max_edits: 3
  reward:
    use_collision: false   # the final rollout is the slow term; the test compares the risk term
    use_plausibility: false
    r_ok: 0.0              # the risk term alone: the editor learns what the test measures
    r_bad: 0.0
ppo:
  num_steps_per_env: 8
  num_learning_epochs: 2
  num_mini_batches: 2
  learning_rate: 0.01     # 0.003 learned on 1 of 3 seeds in 30 iterations under a fair evaluation
  entropy_coef: 0.0
policy:
  encoder: {hidden: 16, subgraph_layers: 1, global_layers: 1, heads: 2, ffn: 16}
  hidden_dims: [32]
