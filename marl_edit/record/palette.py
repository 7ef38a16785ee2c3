"""The recording's colours (RGBA 0-255) and line radii [m]: one place for writer and reader."""

from __future__ import annotations

KIND_COLORS: dict[str, tuple[int, int, int, int]] = {
    "original": (90, 140, 200, 255),
    "perturbed": (255, 150, 0, 255),
    "added": (0, 200, 220, 255),
    "reconfigured": (230, 210, 0, 255),
}
"""Agent box colour by what the edits did to it."""
HIT = (255, 0, 255, 255)
"""The agent (or region) the AV hit in its drive (magenta)."""
SAFE = (0, 200, 0, 255)
"""An anchor (or the AV with a safe anchor left): green."""
UNSAFE = (220, 0, 0, 255)
"""An unsafe anchor (or the AV with none left): red."""
LANE = (150, 150, 150, 255)
REGION = (60, 60, 60, 255)
DRIVEN = (20, 20, 20, 255)
"""The path the planner drove."""
RADIUS = 0.1
"""Line radius of boxes, lanes, paths [m]."""
HIT_RADIUS = 0.4
"""Line radius of the hit agent's box [m]."""


def pack(rgba: tuple[int, int, int, int]) -> int:
    """RGBA -> rerun's packed u32 0xRRGGBBAA."""
    r, g, b, a = rgba
    return (r << 24) | (g << 16) | (b << 8) | a


def unpack(value: int) -> tuple[int, int, int, int]:
    """Rerun's packed u32 0xRRGGBBAA -> RGBA."""
    return ((value >> 24) & 255, (value >> 16) & 255, (value >> 8) & 255, value & 255)
