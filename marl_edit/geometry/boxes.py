"""Oriented boxes ``(x, y, yaw, length, width)``: centre [m], heading [rad], extent along the
heading [m] and across it [m]."""

from __future__ import annotations

import torch

CORNER_SIGNS = ((-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0))
"""Local corner coordinates in units of (length / 2, width / 2), counter-clockwise in the maths
sense (from +x towards +y): rear-left, front-left, front-right, rear-right. "Left" is the
driver's left, which is -y in the project's y-right frame."""


def as_float(box: torch.Tensor) -> torch.Tensor:
    """The tensor in a dtype geometry is computed in (float32 or float64, the input's if it is
    one; float16/bfloat16 and integers become float32)."""
    if box.dtype in (torch.float32, torch.float64):
        return box
    return box.to(torch.float32)


def corner_xy(box: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Corner coordinates as two tensors (x, y), each [..., 4] (see :func:`box_corners`)."""
    x, y, yaw, length, width = box.unbind(-1)
    signs = torch.tensor(CORNER_SIGNS, dtype=box.dtype, device=box.device)  # [4, 2]
    dx = 0.5 * length[..., None] * signs[:, 0]  # [..., 4]
    dy = 0.5 * width[..., None] * signs[:, 1]
    c, s = torch.cos(yaw)[..., None], torch.sin(yaw)[..., None]
    return x[..., None] + c * dx - s * dy, y[..., None] + s * dx + c * dy


def box_corners(box: torch.Tensor) -> torch.Tensor:
    """Corners of oriented boxes [m].

    Order: rear-left, front-left, front-right, rear-right, i.e. counter-clockwise in the maths sense
    (from +x towards +y; positive shoelace area), where "left" is the driver's left (-y in the
    project's y-right frame). Corner k = centre + R(yaw) @ (s_l * length / 2, s_w * width / 2)
    with R(yaw) = [[cos, -sin], [sin, cos]] and (s_l, s_w) = (-,-), (+,-), (+,+), (-,+).

    Shape: [..., 5] -> [..., 4, 2].
    """
    return torch.stack(corner_xy(as_float(box)), -1)


def bounding_radius(length: torch.Tensor, width: torch.Tensor) -> torch.Tensor:
    """Radius of a box's circumscribed circle, sqrt(l^2 + w^2) / 2 [m]."""
    return 0.5 * torch.sqrt(length**2 + width**2)
