# marl-edit data build: cut recordings into fixed windows cached with a manifest.
source: commonroad      # commonroad | argoverse2 | highway (embedded default, no download)
paths: []               # empty: $MARL_EDIT_DATA/train (CommonRoad)
split: null             # train | heldout; null: held-out iff a path contains a 'heldout' folder
out: null               # null: $MARL_EDIT_CACHE/datasets/<name>
world: highway          # highway source only
n: 64
seed: 0
workers: 2
force: false            # true: rebuild even if nothing changed
quiet: false
window:
  history_steps: 10     # 1 s at 10 Hz
  future_steps: 50      # 5 s
  stride: 10
  centric: agent        # agent | av
  max_agents: 32
  max_lanes: 32
  lane_radius: 100.0
  normalize: true
  min_speed: 0.0
