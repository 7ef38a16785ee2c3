"""Displacement errors between two trajectory sets (e.g. the AV vs an imitation planner).

With a joint mask m_t (pass ``valid_a & valid_b``) and d_t = ||a_t - b_t||_2 [m]:

    ADE = sum_t m_t d_t / sum_t m_t            (average displacement error, "L2 distance")
    FDE = d_{t*},  t* = max{t : m_t}           (final displacement error, at the last valid step)

Both are valid where at least one step is; 0 elsewhere. Differences are taken in float64, so
float32 positions far from the origin do not lose precision; results come back in the input dtype.
"""

from __future__ import annotations

import torch

from marl_edit.metrics.registry import register


def _check(a: torch.Tensor, b: torch.Tensor, valid: torch.Tensor) -> None:
    if (
        a.shape != b.shape
        or a.dim() < 2
        or a.shape[-1] != 2
        or a.shape[-2] < 1
        or a.shape[:-1] != valid.shape
    ):
        raise ValueError(
            f"need a, b [..., T, 2] and valid [..., T]; got {tuple(a.shape)}, "
            f"{tuple(b.shape)}, {tuple(valid.shape)}"
        )


@register("pointwise_l2")
def pointwise_l2(a: torch.Tensor, b: torch.Tensor, valid: torch.Tensor):
    """d_t = ||a_t - b_t||_2 [m], 0 where invalid. Shapes: [..., T, 2] x2, [..., T] -> ([..., T],
    [..., T])."""
    _check(a, b, valid)
    m = valid.to(torch.bool)
    d = (a.to(torch.float64) - b.to(torch.float64)).norm(dim=-1)
    d = torch.where(m, d, torch.zeros_like(d))
    return d.to(a.dtype if a.is_floating_point() else torch.float32), m


@register("ade")
def ade(a: torch.Tensor, b: torch.Tensor, valid: torch.Tensor):
    """Average displacement error [m]. Shapes: [..., T, 2] x2, [..., T] -> ([...], [...])."""
    d, m = pointwise_l2(a, b, valid)
    n = m.sum(-1)
    out_valid = n > 0
    value = (d.to(torch.float64) * m).sum(-1) / n.clamp(min=1)
    return value.to(d.dtype), out_valid


@register("fde")
def fde(a: torch.Tensor, b: torch.Tensor, valid: torch.Tensor):
    """Final displacement error at the last valid step [m]. Shapes as :func:`ade`."""
    d, m = pointwise_l2(a, b, valid)
    steps = torch.arange(m.shape[-1], device=m.device)
    last = torch.where(m, steps, torch.full_like(steps, -1)).amax(-1)  # -1: no valid step
    out_valid = last >= 0
    value = d.gather(-1, last.clamp(min=0)[..., None])[..., 0]
    return torch.where(out_valid, value, torch.zeros_like(value)), out_valid
