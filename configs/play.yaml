# marl-edit play: a random editor edits, then the frozen IDM/MOBIL planner drives the result.
scenarios: null         # highway | merge | intersection | commonroad:PATH; null = env.pool
editor: random
planner: idm            # idm | log | package.module:Class | path/to/file.py:Class
episodes: 4
seed: 0                 # env (base draws, edit seeds) and the editor's random draws
quiet: false            # true: no progress bar
random:
  p_terminate: 0.15     # Terminate when another valid meta-action exists
  p_invalid: 0.1        # unmasked draws (any meta-action / slot; usually rejected)
env:
  pool: highway
  pool_size: 16         # base scenarios generated (cached under $MARL_EDIT_CACHE/scenarios)
  pool_seed: 0
  max_agents: 32
  max_regions: 4
  max_edits: 6          # L_max
  traffic: null         # null = replay for highway-env pools, replay-idm for real data
  device: cpu
  edits:
    enabled: [0, 1, 2, 3, 4]   # PERTURB, ADD, RECONFIGURE, UNDRIVABLE, TERMINATE
  reward:
    w_plaus: 1.0
    r_ok: 0.1
    r_bad: 0.5
    w_commonsense: 0.5
    w_risk: 1.0
    w_col: 1.0
    use_plausibility: true
    use_risk: true
    use_collision: true
    model: cvae          # cvae | ar
