"""Frame rotations and changes of frame (2D, the project's y-right frame; yaw from +x to +y).

``rotate``/``unrotate`` take precomputed ``c = cos psi``, ``s = sin psi`` so that a caller that
rotates many tensors into one frame computes them once.
"""

from __future__ import annotations

import torch


def rotate(xy: torch.Tensor, c: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """Rotate by -psi (world -> local axes): [x', y'] = [c x + s y, -s x + c y].

    c, s broadcast against xy[..., 0]. Shape: [..., 2] -> [..., 2].
    """
    x, y = xy[..., 0], xy[..., 1]
    return torch.stack([c * x + s * y, c * y - s * x], -1)


def unrotate(xy: torch.Tensor, c: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """Rotate by +psi (local -> world axes): [x, y] = [c x' - s y', s x' + c y'].

    The inverse of :func:`rotate`. Shape: [..., 2] -> [..., 2].
    """
    x, y = xy[..., 0], xy[..., 1]
    return torch.stack([c * x - s * y, s * x + c * y], -1)


def to_local(xy: torch.Tensor, origin: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
    """Points in the frame of a pose: R(-yaw) (xy - origin).

    xy [..., 2]; origin [..., 2] and yaw [...] broadcast against it.
    """
    return rotate(xy - origin, torch.cos(yaw), torch.sin(yaw))


def to_world(xy: torch.Tensor, origin: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`to_local`: origin + R(yaw) xy."""
    return origin + unrotate(xy, torch.cos(yaw), torch.sin(yaw))


def pairwise_local(xy: torch.Tensor, yaw: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Every point in every pose's frame: (x, y)[..., n, m] = R(-yaw_n) (xy_m - xy_n).

    xy [..., N, 2], yaw [..., N] -> two tensors [..., N, N]. The same rotation as
    :func:`to_local`, without materialising the [..., N, N, 2] pair table (cos / sin once per
    pose, fused multiply-adds): the leader search of replay-IDM traffic runs it every step.
    """
    c, s = torch.cos(yaw)[..., None], torch.sin(yaw)[..., None]
    dx = xy[..., None, :, 0] - xy[..., :, None, 0]
    dy = xy[..., None, :, 1] - xy[..., :, None, 1]
    return torch.addcmul(c * dx, s, dy), torch.addcmul(c * dy, s, dx, value=-1)
