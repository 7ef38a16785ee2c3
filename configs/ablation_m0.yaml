# Ablation M0 (issue "paper tables": M0 Perturb only, no risk model; M1 + AddAgent;
# M2 + Reconfigure; M3 + the anchor risk model). A play config; train / eval jobs take the same
# env section. Every rung keeps the per-edit plausibility and feasibility rewards and the
# planner's at-fault collision term (without the risk model the collision is the only final
# reward). Undrivable is not on the ladder: the full method (configs/play.yaml) is M3 + Undrivable.
#   M0: PERTURB                       final reward: collision
#   M1: PERTURB, ADD                  final reward: collision
#   M2: PERTURB, ADD, RECONFIGURE     final reward: collision
#   M3: PERTURB, ADD, RECONFIGURE     final reward: risk + collision
env:
  pool: highway
  max_edits: 6
  edits:
    enabled: [0, 4]            # PERTURB, TERMINATE
  reward:
    use_plausibility: true
    use_risk: false
    use_collision: true
    model: cvae
