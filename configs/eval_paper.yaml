# marl-edit eval: the paper's Table I and the budget curve from our own runs. Every method edits
# the same held-out bases (pool seed 1000; the editor trained on seed 0) against the same frozen
# planner with the same planner-rollout budget per base; 3 seeds.
#   python tools/train_ablation.py --jobs 2       # the M0-M3 editors (~25 min per rung on one core)
#   marl-edit eval --config configs/eval_paper.yaml out=DIR jobs=2
# The 243 cells of the three highway-env sets took 146 min of cell time on 2 shared cores (README);
# NGSIM heldout/ cells: see the README. Cells are cached per checkpoint bytes: a killed run resumes.
methods: [editor, random, random-agents, bo, advsim, strive]
# editor-agents: the editor without Undrivable (agent edits only: Perturb / AddAgent /
# Reconfigure), compared with random-agents, bo, advsim and strive (the same operation kinds);
# the ablation's M3 is that editor (configs/editor_m3.yaml: enabled [0, 1, 2, 4], the shipped
# recipe), run in its own env config. null: no editor-agents row.
agent_editor_checkpoint: tools/out/ablation/M3/editor.pt
ablation:                   # NAME=CHECKPOINT editors, run like the editor (tools/train_ablation.py)
  - M0=tools/out/ablation/M0/editor.pt     # Perturb only, no risk model
  - M1=tools/out/ablation/M1/editor.pt     # + AddAgent
  - M2=tools/out/ablation/M2/editor.pt     # + Reconfigure
  - M3=tools/out/ablation/M3/editor.pt     # + risk model (the editor = M3 + Undrivable)
ablation_sets: [highway, merge, intersection]   # the rungs trained on highway-env's highway pool
strive_il_proxy_sets: null  # every set: STRIVE through the il planner's own model when il is under test
checkpoint: default         # the shipped editor (its env config is every method's)
planners: [ppo, il, idm]
sets: [highway, merge, intersection, ngsim-heldout]
n_bases: 24                 # NGSIM heldout/ has 26 AV-centric windows
pool_seed: 1000
budget: 8                   # planner rollouts per base scenario (AdvSim: 4 candidates x 2 generations)
seeds: [0, 1, 2]
out: eval-out
threads: 0                  # per process (0: the cores shared out among the jobs)
jobs: 1                     # cells run at once, each in a worker process
device: cpu
quiet: false
