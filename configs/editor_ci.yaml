# marl-edit train, tiny: the whole training loop in a few seconds (CI, smoke tests).
iterations: 2
planner: idm
seed: 0
save_interval: 1
progress: false
env:
  pool: highway
  pool_size: 4
  num_envs: 8
  max_edits: 3
ppo:
  num_steps_per_env: 4
  num_learning_epochs: 1
  num_mini_batches: 2
policy:
  encoder: {hidden: 16, subgraph_layers: 1, global_layers: 1, heads: 2, ffn: 16}
  hidden_dims: [16]
