# marl-edit pretrain planner-ppo: the shipped `ppo` AV planner (marl_edit/assets/planner_ppo.pt,
# written with --install). rsl-rl PPO in our simulator (PlannerVecEnv) on highway-env reset states,
# reactive IDM/MOBIL traffic, highway-env's Kinematics observation, meta-actions and reward.
iterations: 200
seed: 0
envs: [highway-v0]        # highway-v0 | merge-v0: whose reset states form the pool
pool_size: 256            # reset states per env id
pool_seed: 100000         # their first seed (evaluation uses 0 .. N - 1)
num_envs: 64
horizon: 400              # 0.1 s steps per episode (highway-v0: 40 s)
decision_period: 10       # steps per decision (highway-env's 1 Hz)
hidden_dims: [128, 128]
activation: elu
ppo:
  num_steps_per_env: 16   # decisions per env per iteration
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
save_interval: 25
eval_episodes: 20         # highway-v0 seeds 0..19 in our simulator at the end
output: null              # null: $MARL_EDIT_CACHE/train/planner-ppo
device: cpu
threads: 1                # the same thread count gives the same weights
progress: true
install: false
