# CI budget (seconds) of marl-edit pretrain planner-ppo (configs/planner_ppo.yaml is the shipped run).
# rsl-rl PPO in our simulator (PlannerVecEnv) on highway-env reset states, reactive IDM/MOBIL
# traffic, highway-env's Kinematics observation, meta-actions and reward; ~20 s on one thread.
iterations: 2
seed: 0
envs: [highway-v0]        # highway-v0 | merge-v0: whose reset states form the pool
pool_size: 4
pool_seed: 100000         # their first seed (evaluation uses 0 .. N - 1)
num_envs: 4
horizon: 40
decision_period: 10       # steps per decision (highway-env's 1 Hz)
hidden_dims: [16, 16]
activation: elu
ppo:
  num_steps_per_env: 4
  num_learning_epochs: 5
  num_mini_batches: 4
  learning_rate: 0.0003
  schedule: adaptive
  desired_kl: 0.01
  clip_param: 0.2
  entropy_coef: 0.005
  value_loss_coef: 1.0
  gamma: 0.95             # per decision (1 s): a 20 s horizon
  lam: 0.95
  max_grad_norm: 1.0
save_interval: 1
eval_episodes: 2
output: null              # null: $MARL_EDIT_CACHE/train/planner-ppo
device: cpu
threads: 1                # the same thread count gives the same weights
progress: false
install: false
