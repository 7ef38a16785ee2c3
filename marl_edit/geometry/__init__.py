"""Geometry below everything else: angles, frames, boxes, lane polylines, motion, broad phase.

Imports nothing from the rest of the package, so :mod:`marl_edit.scenario`, :mod:`marl_edit.sim`
and everything above can share one copy of each formula.

- :mod:`~marl_edit.geometry.angles`: ``wrap_angle``.
- :mod:`~marl_edit.geometry.frames`: ``rotate``/``unrotate`` (by -psi / +psi), ``to_local``/``to_world``.
- :mod:`~marl_edit.geometry.boxes`: oriented box corners and bounding radii.
- :mod:`~marl_edit.geometry.lanes`: lane polylines as segments (``LaneGeometry``), projection to
  lane coordinates, ``gather_lane``, closest lane, drivable area.
- :mod:`~marl_edit.geometry.trajectory`: per-step displacements -> (yaw, speed).
- :mod:`~marl_edit.geometry.motion`: Savitzky-Golay smoothed speed / accel / jerk / yaw rate.
- :mod:`~marl_edit.geometry.broadphase`: swept-box bounds and candidate pairs.
"""

from marl_edit.geometry.angles import wrap_angle
from marl_edit.geometry.boxes import CORNER_SIGNS, as_float, bounding_radius, box_corners, corner_xy
from marl_edit.geometry.frames import rotate, to_local, to_world, unrotate
from marl_edit.geometry.lanes import LaneGeometry, gather_lane
from marl_edit.geometry.trajectory import headings_from_steps

__all__ = [
    "CORNER_SIGNS",
    "LaneGeometry",
    "as_float",
    "bounding_radius",
    "box_corners",
    "corner_xy",
    "gather_lane",
    "headings_from_steps",
    "rotate",
    "to_local",
    "to_world",
    "unrotate",
    "wrap_angle",
]
