"""L2 distance of a trajectory to a reference one, e.g. the AV's drive to the imitation planner's
plan (the paper's "L2 distance to the imitation planner's trajectory").

With a mask m_t (``valid``, further restricted to steps where both trajectories are finite) and
d_t = ||x_t - r_t||_2 [m]:

    L2 = sum_t m_t d_t / sum_t m_t

valid where at least one step counts; value 0 elsewhere. Non-finite positions (NaN / inf) at a
step drop that step from the mask instead of making the value NaN. Differences are taken in
float64; the value comes back in the input's float dtype. The reference itself (the IL plan from
each scenario's start) comes from :func:`marl_edit.planners.imitation.reference_trajectory`;
this module takes plain tensors (metrics sit below models and planners).
"""

from __future__ import annotations

import torch

from marl_edit.metrics.registry import register


@register("l2_to_il")
def l2_to_reference(traj: torch.Tensor, reference: torch.Tensor, valid: torch.Tensor):
    """Mean L2 distance per trajectory [m] (module docstring).

    Shapes: traj [..., T, 2], reference [..., T, 2], valid [..., T] -> (value [...], valid [...]).
    """
    if (
        traj.shape != reference.shape
        or traj.dim() < 2
        or traj.shape[-1] != 2
        or traj.shape[:-1] != valid.shape
    ):
        raise ValueError(
            f"need traj, reference [..., T, 2] and valid [..., T]; got {tuple(traj.shape)}, "
            f"{tuple(reference.shape)}, {tuple(valid.shape)}"
        )
    a, b = traj.to(torch.float64), reference.to(torch.float64)
    finite = torch.isfinite(a).all(-1) & torch.isfinite(b).all(-1)
    m = valid.to(torch.bool) & finite
    diff = torch.where(m[..., None], a - b, torch.zeros_like(a))
    d = diff.norm(dim=-1)
    n = m.sum(-1)
    value = (d * m).sum(-1) / n.clamp(min=1)
    dtype = traj.dtype if traj.is_floating_point() else torch.float32
    return value.to(dtype), n > 0
