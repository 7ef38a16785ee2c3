"""Collision rate of a set of scenarios.

collided_b = OR_t (flag_{b,t} AND valid_{b,t})               (per scenario)
rate       = sum_b [collided_b AND valid_b] / sum_b valid_b   (fraction of valid scenarios)
"""

from __future__ import annotations

import math

import torch

from marl_edit.metrics.registry import register


def scenario_collided(step_collided: torch.Tensor, step_valid: torch.Tensor | None = None):
    """Per-scenario collision from per-step flags: any valid step flagged.

    Shapes: [..., T] (bool) and optional [..., T] -> ([...] collided, [...] valid), where a
    scenario is valid if it has at least one valid step.
    """
    flag = step_collided.to(torch.bool)
    if step_valid is None:
        step_valid = torch.ones_like(flag)
    if step_valid.shape != flag.shape:
        raise ValueError(
            f"step_collided {tuple(flag.shape)} and step_valid {tuple(step_valid.shape)} differ"
        )
    m = step_valid.to(torch.bool)
    return (flag & m).any(-1), m.any(-1)


@register("collision_rate")
def collision_rate(collided: torch.Tensor, valid: torch.Tensor):
    """(rate, count): fraction and number of valid scenarios that collided.

    Shapes: [B] bool, [B] bool -> (0-d float64 tensor in [0, 1], 0-d long tensor).
    Raises ValueError when no scenario is valid (a rate of 0 would be misleading).
    """
    if collided.shape != valid.shape:
        raise ValueError(f"collided {tuple(collided.shape)} and valid {tuple(valid.shape)} differ")
    m = valid.to(torch.bool)
    total = m.sum()
    if total == 0:
        raise ValueError("collision_rate: no valid scenarios")
    count = (collided.to(torch.bool) & m).sum()
    return count.to(torch.float64) / total.to(torch.float64), count


def wilson_interval(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a rate k / n (95 % for z = 1.96); (nan, nan) for n = 0.

    (p + z^2 / 2n -+ z sqrt(p (1 - p) / n + z^2 / 4n^2)) / (1 + z^2 / n), p = k / n.
    """
    if n == 0:
        return (float("nan"), float("nan"))
    p = k / n
    d = 1 + z * z / n
    c = p + z * z / (2 * n)
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return (max(0.0, (c - h) / d), min(1.0, (c + h) / d))  # rounding may cross 0 or 1
