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
