"""Batched simulator: kinematics, controllers, IDM/MOBIL, collisions, rules, rollout."""
