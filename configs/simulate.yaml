# marl-edit simulate: roll the IDM/MOBIL planner out on recorded highway-env traffic.
world: highway          # highway | merge | intersection
n: 64                   # scenarios
seed: 0
horizon: null           # steps of 0.1 s; null = the whole 5 s future
planner: idm
traffic_mode: replay    # replay | idm | replay-idm (logged paths, IDM braking for a leader)
reactive: false         # true: traffic_mode idm (other agents drive IDM/MOBIL)
device: cpu
workers: 2
cache: true             # reuse recorded scenarios from $MARL_EDIT_CACHE/scenarios
quiet: false            # true: no progress bar
traffic:
  n_agents: 30
  history_steps: 10
  future_steps: 50
  warmup_steps: 20
  vehicles_count: [25, 40]
  density: [0.8, 1.6]
  lanes_count: [3, 4]
  target_speed: [20.0, 30.0]
