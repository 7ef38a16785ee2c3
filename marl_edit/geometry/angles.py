"""Angles."""

from __future__ import annotations

import math

import torch


def wrap_angle(a: torch.Tensor) -> torch.Tensor:
    """Wrap to [-pi, pi): ``remainder(a + pi, 2 pi) - pi`` (highway-env's ``wrap_to_pi``)."""
    return torch.remainder(a + math.pi, 2 * math.pi) - math.pi
