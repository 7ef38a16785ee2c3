"""Positions -> (yaw, speed): the heading and speed of a path given as per-step displacements."""

from __future__ import annotations

import torch


def headings_from_steps(
    d: torch.Tensor,
    yaw0: torch.Tensor,
    dt: float,
    min_move: float,
    step: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Yaw and speed along a path of per-step displacements.

    yaw_t = atan2(d_t) where |d_t| >= min_move, else the yaw of the last such step (``yaw0``
    before the first): a (near-)stationary step has no direction of its own. speed_t = |d_t| / dt.

    d [..., H, 2] world-frame displacements [m]; yaw0 [...] (broadcast against d[..., 0, 0]);
    ``step`` [..., H]: |d_t| if the caller has it. Returns (yaw [..., H] [rad], speed [..., H] [m/s]).
    """
    if step is None:
        step = d.norm(dim=-1)
    yaw_raw = torch.atan2(d[..., 1], d[..., 0])
    k = torch.arange(step.shape[-1], device=d.device).expand_as(step)
    last = torch.where(step >= min_move, k, torch.full_like(k, -1)).cummax(-1).values
    held = yaw_raw.gather(-1, last.clamp(min=0))
    yaw = torch.where(last >= 0, held, yaw0[..., None].expand_as(held))
    return yaw, step / dt
