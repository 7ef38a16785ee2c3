"""Swept-box broad phase: axis-aligned bounds of box trajectories over windows of steps, and
the candidate (box, box, window) triples whose bounds meet.

A box trajectory [..., H, 5] is enclosed per window of ``window`` steps by the axis-aligned
bounds of its centres +- its bounding radius. Two boxes that overlap at some step of a window
have centres within the sum of their radii, so their window bounds meet: the broad phase drops
no overlapping pair. The exact test of the survivors is ``sim.collision.overlap_with``.
"""

from __future__ import annotations

import torch

from marl_edit.geometry.boxes import bounding_radius

FAR = 1e30
"""Offset [m] that moves invalid steps out of the swept bounds (finite in float32)."""

Bounds = tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]
"""(xmin, ymin, xmax, ymax), each [..., W]."""


def window_reduce(x: torch.Tensor, window: int, op) -> torch.Tensor:
    """Reduce x [..., W * window] over consecutive windows with an elementwise ``op``
    (torch.minimum / torch.maximum): a chain of window - 1 vectorised ops, much faster on CPU
    than ``amin`` over a short last axis. Returns [..., W]."""
    x = x.unflatten(-1, (-1, window))
    out = x[..., 0]
    for i in range(1, window):
        out = op(out, x[..., i])
    return out


def swept_bounds(
    box: torch.Tensor, valid: torch.Tensor | None, window: int, radius: torch.Tensor | None = None
) -> Bounds:
    """Axis-aligned bounds of box trajectories over windows of ``window`` steps.

    Each box is enclosed by its bounding circle, of radius ``radius`` [...] if given, else
    r = sqrt(l_max^2 + w_max^2) / 2 with the largest length and width over time; the bounds are
    those of the centres +- r over the window. box [..., H, 5], valid [..., H] or None
    -> (xmin, ymin, xmax, ymax), each [..., W] with W = ceil(H / window); empty (about
    (+1e30, -1e30)) where a window has no valid step.
    """
    h = box.shape[-2]
    w = -(-h // window)
    pad = w * window - h
    if radius is None:
        radius = bounding_radius(box[..., 3].amax(-1), box[..., 4].amax(-1))
    r = radius[..., None]
    x, y = box[..., 0], box[..., 1]  # [..., H]
    if pad:  # repeat the last step into the padding
        x = torch.cat([x, x[..., -1:].expand(*x.shape[:-1], pad)], -1)
        y = torch.cat([y, y[..., -1:].expand(*y.shape[:-1], pad)], -1)
        if valid is not None:
            valid = torch.cat([valid, valid[..., -1:].expand(*valid.shape[:-1], pad)], -1)
    if valid is None:
        lo_x, hi_x, lo_y, hi_y = x, x, y, y
    else:  # push invalid steps out of the min / max (a finite penalty: no inf - inf = NaN)
        pen = (~valid).to(box.dtype) * FAR
        lo_x, hi_x, lo_y, hi_y = x + pen, x - pen, y + pen, y - pen
    return (
        window_reduce(lo_x, window, torch.minimum) - r,
        window_reduce(lo_y, window, torch.minimum) - r,
        window_reduce(hi_x, window, torch.maximum) + r,
        window_reduce(hi_y, window, torch.maximum) + r,
    )


def candidate_windows(a: Bounds, t: Bounds) -> tuple[torch.Tensor, ...]:
    """(a box, t box, window) triples whose swept bounds meet, in two stages.

    a: bounds [B, M, W] of the M query boxes (e.g. AV anchors); t: bounds [B, K, W] of K targets.
    1. Each target window against the union of the scenario's M query windows (cheap, [B, K, W]).
    2. Each kept target window against each query box's window ([P1, M]).
    Returns (b, m, k, w), each [P] (long).
    """
    ax0, ay0, ax1, ay1 = a
    tx0, ty0, tx1, ty1 = t
    ux0, uy0 = ax0.amin(1, keepdim=True), ay0.amin(1, keepdim=True)
    ux1, uy1 = ax1.amax(1, keepdim=True), ay1.amax(1, keepdim=True)
    near = (ux0 <= tx1) & (tx0 <= ux1) & (uy0 <= ty1) & (ty0 <= uy1)
    pb, pk, pw = near.nonzero().unbind(-1)  # [P1]
    bx0, by0, bx1, by1 = (c[pb, :, pw] for c in a)
    cx0, cy0, cx1, cy1 = (c[pb, pk, pw][:, None] for c in t)
    meet = (bx0 <= cx1) & (cx0 <= bx1) & (by0 <= cy1) & (cy0 <= by1)
    p1, cm = meet.nonzero().unbind(-1)  # [P2]
    return pb[p1], cm, pk[p1], pw[p1]
