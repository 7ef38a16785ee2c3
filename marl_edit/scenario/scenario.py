"""The canonical batched scenario type.

A scenario is the unordered set (V, T) of the paper: V, the editable agents, and T, the static
context (lane polylines, drivable area, undrivable regions). Everything in the project passes
scenarios around as one :class:`Scenario`, a frozen struct of tensors with a leading batch axis.

Frame convention (the one highway-env uses): x forward along the road where possible, y to the
*right* of +x (a y-down screen), yaw measured from +x towards +y. Left/right lane neighbours are
the driver's left/right in that frame. Sources recorded in a y-left frame (CommonRoad) are
mirrored on load (y -> -y, yaw -> -yaw).

Shapes: ``B`` scenarios, ``N`` agents (agent 0 is the AV), ``T`` time steps, ``L`` lanes,
``P`` points per lane polyline, ``S`` successors per lane, ``R`` undrivable regions.
Missing data is marked by masks, never by NaN.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from collections.abc import Sequence

import torch

from marl_edit.errors import MarlEditError
from marl_edit.geometry.boxes import box_corners

DT = 0.1
"""Default time step [s] (10 Hz)."""


class AgentType(enum.IntEnum):
    """Closed set of agent classes stored in ``agent_type``."""

    CAR = 0
    TRUCK = 1
    BUS = 2
    MOTORCYCLE = 3
    BICYCLE = 4
    PEDESTRIAN = 5
    STATIC = 6
    OTHER = 7

    @property
    def is_vehicle(self) -> bool:
        """Cars, trucks, buses and motorcycles: what the lane rules and the vehicle metrics treat as
        a vehicle (not bicycles, pedestrians, static objects)."""
        return self <= AgentType.MOTORCYCLE

    @staticmethod
    def vehicle_mask(agent_type: torch.Tensor) -> torch.Tensor:
        """:attr:`is_vehicle` of a tensor of codes. Shape: [...] -> bool [...]."""
        return agent_type <= int(AgentType.MOTORCYCLE)


class ScenarioError(MarlEditError):
    """A scenario field holds a bad value; the message names the field (and file, if any)."""


# Field name -> (expected dtype kind, shape letters). Used by validate() and the io module.
FIELDS: dict[str, tuple[str, tuple[str, ...]]] = {
    "agent_xy": ("float", ("B", "N", "T", "2")),
    "agent_yaw": ("float", ("B", "N", "T")),
    "agent_speed": ("float", ("B", "N", "T")),
    "agent_valid": ("bool", ("B", "N", "T")),
    "agent_size": ("float", ("B", "N", "2")),
    "agent_type": ("long", ("B", "N")),
    "lane_xy": ("float", ("B", "L", "P", "2")),
    "lane_valid": ("bool", ("B", "L", "P")),
    "lane_width": ("float", ("B", "L")),
    "lane_half_width": ("float", ("B", "L", "P", "2")),
    "lane_open": ("bool", ("B", "L", "2")),
    "lane_speed_limit": ("float", ("B", "L")),
    "lane_left": ("long", ("B", "L")),
    "lane_right": ("long", ("B", "L")),
    "lane_succ": ("long", ("B", "L", "S")),
    "region_box": ("float", ("B", "R", "5")),
    "region_valid": ("bool", ("B", "R")),
}
FLOAT_FIELDS = tuple(k for k, (kind, _) in FIELDS.items() if kind == "float")
INDEX_FIELDS = ("lane_left", "lane_right", "lane_succ")  # -1 = none, else a lane index
LANE_SHAPE_FIELDS = ("lane_xy", "lane_valid", "lane_width")
"""Replacing all three with new lane counts, and not ``lane_half_width`` / ``lane_open``,
re-derives those from the new lanes (see :meth:`Scenario.replace`)."""
DEFAULTED_FIELDS = ("lane_half_width", "lane_open")
"""Fields a constructor may omit (None): derived from the others in ``__post_init__``."""


def default_half_width(lane_width: torch.Tensor, lane_valid: torch.Tensor) -> torch.Tensor:
    """Constant strips: (left, right) = lane_width / 2 at every real point, 0 at padding.

    lane_width [B, L], lane_valid [B, L, P] -> [B, L, P, 2]. The drivable area of a lane built
    from this is exactly the old centre-line +- width / 2 strip (highway-env's lanes).
    """
    half = (lane_width * 0.5)[:, :, None, None] * lane_valid[..., None]
    return half.expand(*lane_valid.shape, 2).contiguous()


@dataclasses.dataclass(frozen=True)
class Scenario:
    """A batch of B driving scenarios. Agent 0 of every scenario is the AV."""

    agent_xy: torch.Tensor
    """Agent centre positions [m]. Shape: [B, N, T, 2]."""
    agent_yaw: torch.Tensor
    """Agent headings [rad]. Shape: [B, N, T]."""
    agent_speed: torch.Tensor
    """Agent speeds along the heading [m/s]. Shape: [B, N, T]."""
    agent_valid: torch.Tensor
    """True where the agent's state at that step is observed. Shape: [B, N, T]."""
    agent_size: torch.Tensor
    """Box (length, width) [m]. Shape: [B, N, 2]."""
    agent_type: torch.Tensor
    """:class:`AgentType` codes. Shape: [B, N]."""
    lane_xy: torch.Tensor
    """Lane centreline polylines in driving direction [m]. Shape: [B, L, P, 2]."""
    lane_valid: torch.Tensor
    """True for real polyline points (a prefix of each row). Shape: [B, L, P]."""
    lane_width: torch.Tensor
    """Lane width [m] (one number per lane: what the controllers, IDM/MOBIL and the observation
    use). Shape: [B, L]."""
    lane_speed_limit: torch.Tensor
    """Speed limit [m/s]; 0 where unknown. Shape: [B, L]."""
    lane_left: torch.Tensor
    """Index of the neighbour lane on the driver's left, -1 if none. Shape: [B, L]."""
    lane_right: torch.Tensor
    """Index of the neighbour lane on the driver's right, -1 if none. Shape: [B, L]."""
    lane_succ: torch.Tensor
    """Indices of successor lanes, -1 padded. Shape: [B, L, S]."""
    region_box: torch.Tensor
    """Undrivable regions as boxes (x, y, yaw, length, width). Shape: [B, R, 5]."""
    region_valid: torch.Tensor
    """True for real regions. Shape: [B, R]."""
    dt: float = DT
    """Time step [s]."""
    t_now: int = 10
    """Index of "now": steps < t_now are history, steps > t_now are the future."""
    scenario_id: tuple[str, ...] = ()
    """Optional provenance string per scenario (source file, world, seed). Length B or 0."""
    lane_half_width: torch.Tensor | None = None
    """The lane's real extent: distance from the centreline to its (left, right) boundary at
    each polyline point [m], >= 0, 0 at padded points; left = the driver's left (towards
    -lat, see :mod:`marl_edit.geometry.lanes`). The drivable area
    (:func:`marl_edit.geometry.lanes.on_road`) interpolates it linearly along each segment.
    Omitted (None): lane_width / 2 on both sides (:func:`default_half_width`), which is what
    highway-env worlds and hand-built roads use. Shape: [B, L, P, 2]."""

    lane_open: torch.Tensor | None = None
    """True where the map goes on beyond a lane's (start, end): the road continues but is not
    mapped (a recording's edge, a window's cut), unlike a real dead end. The drivable area runs
    :data:`marl_edit.geometry.lanes.OPEN_END_RUNOUT` metres past an open end. Omitted (None):
    every end closed, the old drivable area. Shape: [B, L, 2]."""

    def __post_init__(self):
        if self.lane_half_width is None:
            lw, lv = self.lane_width, self.lane_valid
            if isinstance(lw, torch.Tensor) and isinstance(lv, torch.Tensor):
                ok = lw.dim() == 2 and lv.dim() == 3 and lw.shape == lv.shape[:2]
                if ok and lw.is_floating_point():
                    half = default_half_width(lw, lv)
                else:  # malformed: leave the finding to validate() (it names lane_width)
                    half = torch.zeros(0, 0, 0, 2)
                object.__setattr__(self, "lane_half_width", half)
        if self.lane_open is None:
            lv = self.lane_valid
            shape = lv.shape[:2] if isinstance(lv, torch.Tensor) and lv.dim() == 3 else (0, 0)
            device = lv.device if isinstance(lv, torch.Tensor) else None
            closed = torch.zeros(*shape, 2, dtype=torch.bool, device=device)
            object.__setattr__(self, "lane_open", closed)

    # ----------------------------------------------------------------------------- sizes
    @property
    def batch_size(self) -> int:
        return self.agent_xy.shape[0]

    @property
    def num_agents(self) -> int:
        return self.agent_xy.shape[1]

    @property
    def num_steps(self) -> int:
        return self.agent_xy.shape[2]

    @property
    def num_lanes(self) -> int:
        return self.lane_xy.shape[1]

    @property
    def device(self) -> torch.device:
        return self.agent_xy.device

    @property
    def dtype(self) -> torch.dtype:
        return self.agent_xy.dtype

    # ----------------------------------------------------------------------------- derived
    @property
    def agent_exists(self) -> torch.Tensor:
        """True for agents valid at any step. Shape: [B, N]."""
        return self.agent_valid.any(-1)

    @property
    def agent_box(self) -> torch.Tensor:
        """Oriented boxes (x, y, yaw, length, width) per step. Shape: [B, N, T, 5]."""
        size = self.agent_size[:, :, None, :].expand(-1, -1, self.num_steps, -1)
        return torch.cat([self.agent_xy, self.agent_yaw[..., None], size], dim=-1)

    @property
    def corners(self) -> torch.Tensor:
        """Box corners, counter-clockwise in the maths sense from rear-left. Shape: [B, N, T, 4, 2]."""
        return box_corners(self.agent_box)

    @property
    def velocity(self) -> torch.Tensor:
        """Velocity vector speed * (cos yaw, sin yaw) [m/s]; 0 where invalid. Shape: [B, N, T, 2]."""
        v = self.agent_speed[..., None] * torch.stack(
            [torch.cos(self.agent_yaw), torch.sin(self.agent_yaw)], -1
        )
        return v * self.agent_valid[..., None]

    @property
    def speed(self) -> torch.Tensor:
        """Speed [m/s], 0 where invalid. Shape: [B, N, T]."""
        return self.agent_speed * self.agent_valid

    @property
    def logged_accel(self) -> torch.Tensor:
        """Raw finite difference of the logged speed channel, a_t = (v_t - v_{t-1}) / dt [m/s^2].

        Valid only where both steps are valid (see :attr:`logged_accel_valid`); 0 elsewhere.
        Shape: [B, N, T-1]. Not the realism metrics' acceleration: that one is smoothed from the
        positions (:func:`marl_edit.geometry.motion.smoothed_motion`).
        """
        a = (self.agent_speed[..., 1:] - self.agent_speed[..., :-1]) / self.dt
        return a * self.logged_accel_valid

    @property
    def logged_accel_valid(self) -> torch.Tensor:
        """Shape: [B, N, T-1]."""
        return self.agent_valid[..., 1:] & self.agent_valid[..., :-1]

    @property
    def logged_jerk(self) -> torch.Tensor:
        """Raw finite difference of :attr:`logged_accel`, j_t = (a_t - a_{t-1}) / dt [m/s^3]; 0
        where invalid. Shape: [B, N, T-2]."""
        a = self.logged_accel
        return (a[..., 1:] - a[..., :-1]) / self.dt * self.logged_jerk_valid

    @property
    def logged_jerk_valid(self) -> torch.Tensor:
        """Shape: [B, N, T-2]."""
        v = self.logged_accel_valid
        return v[..., 1:] & v[..., :-1]

    @property
    def lane_length(self) -> torch.Tensor:
        """Arc length of each lane polyline [m]. Shape: [B, L]."""
        seg = (self.lane_xy[:, :, 1:] - self.lane_xy[:, :, :-1]).norm(dim=-1)
        seg_valid = self.lane_valid[:, :, 1:] & self.lane_valid[:, :, :-1]
        return (seg * seg_valid).sum(-1)

    def state_at(self, t: int) -> torch.Tensor:
        """Agent state (x, y, yaw, speed) at step t. Shape: [B, N, 4]."""
        return torch.cat(
            [
                self.agent_xy[:, :, t],
                self.agent_yaw[:, :, t, None],
                self.agent_speed[:, :, t, None],
            ],
            -1,
        )

    # ----------------------------------------------------------------------------- transforms
    def tensors(self) -> dict[str, torch.Tensor]:
        return {k: getattr(self, k) for k in FIELDS}

    def replace(self, **changes) -> Scenario:
        """A copy with some fields replaced (the original is never mutated).

        A new lane set (``lane_xy``, ``lane_valid`` and ``lane_width`` all given, with another
        shape [B, L, P], and no ``lane_half_width`` / ``lane_open``) gets constant strips of its
        own ``lane_width`` (:func:`default_half_width`) and closed ends: the old extent no
        longer fits it.
        """
        if all(k in changes for k in LANE_SHAPE_FIELDS):
            new_valid = changes["lane_valid"]
            if tuple(new_valid.shape) != tuple(self.lane_half_width.shape[:3]):
                changes = {k: None for k in DEFAULTED_FIELDS} | changes
        return dataclasses.replace(self, **changes)

    def to(
        self, device: torch.device | str | None = None, dtype: torch.dtype | None = None
    ) -> Scenario:
        """Move to a device; ``dtype`` converts the float fields only."""
        out = {}
        for k, v in self.tensors().items():
            v = v.to(device) if device is not None else v
            if dtype is not None and k in FLOAT_FIELDS:
                v = v.to(dtype)
            out[k] = v
        return self.replace(**out)

    def index(self, idx: int | slice | Sequence[int] | torch.Tensor) -> Scenario:
        """Select scenarios along the batch axis (an int keeps the axis).

        Negative indices count from the end; a bool tensor of shape [B] selects where True.
        """
        if isinstance(idx, int):
            idx = [idx]
        if isinstance(idx, slice):
            ids = list(range(self.batch_size))[idx]
        else:
            sel = torch.as_tensor(idx)
            if sel.dtype == torch.bool:
                if sel.shape != (self.batch_size,):
                    raise IndexError(
                        f"Scenario.index: bool mask of shape {tuple(sel.shape)} for batch size {self.batch_size}"
                    )
                sel = sel.nonzero().flatten()
            ids = [int(i) for i in sel.reshape(-1).tolist()]
            ids = [i + self.batch_size if -self.batch_size <= i < 0 else i for i in ids]
        sel = torch.as_tensor(ids, dtype=torch.long, device=self.device)
        out = {k: v.index_select(0, sel) for k, v in self.tensors().items()}
        sid = tuple(self.scenario_id[i] for i in ids) if self.scenario_id else ()
        return self.replace(**out, scenario_id=sid)

    def __getitem__(self, idx) -> Scenario:
        return self.index(idx)

    def __len__(self) -> int:
        return self.batch_size

    def pad(
        self,
        *,
        agents: int | None = None,
        lanes: int | None = None,
        points: int | None = None,
        succ: int | None = None,
        regions: int | None = None,
    ) -> Scenario:
        """Pad axes up to the given sizes with invalid entries (never truncates)."""
        target = {"N": agents, "L": lanes, "P": points, "S": succ, "R": regions}
        out = {}
        for k, (_kind, letters) in FIELDS.items():
            v = getattr(self, k)
            for axis, letter in enumerate(letters):
                want = target.get(letter)
                if want is None or v.shape[axis] >= want:
                    continue
                shape = list(v.shape)
                shape[axis] = want - v.shape[axis]
                fill = (
                    -1 if k in INDEX_FIELDS else (int(AgentType.OTHER) if k == "agent_type" else 0)
                )
                v = torch.cat([v, torch.full(shape, fill, dtype=v.dtype, device=v.device)], axis)
            out[k] = v
        return self.replace(**out)

    @staticmethod
    def stack(scenarios: Sequence[Scenario]) -> Scenario:
        """Concatenate along the batch axis, padding N, L, P, S, R to the largest."""
        if not scenarios:
            raise ScenarioError("Scenario.stack: empty list")
        first = scenarios[0]
        for s in scenarios:
            if s.dt != first.dt or s.t_now != first.t_now or s.num_steps != first.num_steps:
                raise ScenarioError(
                    "Scenario.stack: dt/t_now/T differ "
                    f"({s.dt}, {s.t_now}, {s.num_steps}) vs ({first.dt}, {first.t_now}, {first.num_steps})"
                )
        sizes = {
            "agents": max(s.num_agents for s in scenarios),
            "lanes": max(s.num_lanes for s in scenarios),
            "points": max(s.lane_xy.shape[2] for s in scenarios),
            "succ": max(s.lane_succ.shape[2] for s in scenarios),
            "regions": max(s.region_box.shape[1] for s in scenarios),
        }
        padded = [s.pad(**sizes) for s in scenarios]
        out = {k: torch.cat([getattr(s, k) for s in padded], 0) for k in FIELDS}
        ids: tuple[str, ...] = ()
        if all(s.scenario_id for s in scenarios):
            ids = tuple(i for s in scenarios for i in s.scenario_id)
        return first.replace(**out, scenario_id=ids)

    # ----------------------------------------------------------------------------- checks
    def validate(self, source: str | None = None) -> Scenario:
        """Check shapes, dtypes and values; raise :class:`ScenarioError` naming the bad field.

        ``source`` (a file name, say) is prefixed to the message. Returns self to allow chaining.
        """
        where = f"{source}: " if source else ""
        dims: dict[str, int] = {"2": 2, "5": 5}
        for name, (kind, letters) in FIELDS.items():
            v = getattr(self, name, None)
            if not isinstance(v, torch.Tensor):
                raise ScenarioError(
                    f"{where}field '{name}' must be a torch.Tensor, got {type(v).__name__}"
                )
            if v.dim() != len(letters):
                raise ScenarioError(
                    f"{where}field '{name}' must have shape [{', '.join(letters)}], got {tuple(v.shape)}"
                )
            ok_dtype = {
                "float": v.is_floating_point(),
                "bool": v.dtype == torch.bool,
                "long": v.dtype in (torch.int64, torch.int32),
            }[kind]
            if not ok_dtype:
                raise ScenarioError(f"{where}field '{name}' must be {kind}, got {v.dtype}")
            for axis, letter in enumerate(letters):
                size = v.shape[axis]
                if letter not in dims:
                    dims[letter] = size
                elif dims[letter] != size:
                    raise ScenarioError(
                        f"{where}field '{name}' axis {axis} ({letter}) has size {size}, "
                        f"expected {dims[letter]} as in the other fields (shape {tuple(v.shape)})"
                    )
            if v.device != self.agent_xy.device:
                raise ScenarioError(
                    f"{where}field '{name}' is on {v.device}, agent_xy on {self.agent_xy.device}"
                )
        if not (isinstance(self.dt, float | int) and math.isfinite(self.dt) and self.dt > 0):
            raise ScenarioError(f"{where}field 'dt' must be a positive number, got {self.dt!r}")
        if not (isinstance(self.t_now, int) and 0 <= self.t_now < dims["T"]):
            raise ScenarioError(
                f"{where}field 't_now' must be an int in [0, {dims['T']}), got {self.t_now!r}"
            )
        if self.scenario_id and len(self.scenario_id) != dims["B"]:
            raise ScenarioError(
                f"{where}field 'scenario_id' has {len(self.scenario_id)} entries for {dims['B']} scenarios"
            )
        masks = {
            "agent_xy": self.agent_valid[..., None].expand_as(self.agent_xy),
            "agent_yaw": self.agent_valid,
            "agent_speed": self.agent_valid,
            "agent_size": self.agent_exists[..., None].expand_as(self.agent_size),
            "lane_xy": self.lane_valid[..., None].expand_as(self.lane_xy),
            "lane_width": self.lane_valid.any(-1),
            "lane_half_width": self.lane_valid[..., None].expand_as(self.lane_half_width),
            "lane_speed_limit": self.lane_valid.any(-1),
            "region_box": self.region_valid[..., None].expand_as(self.region_box),
        }
        for name, mask in masks.items():
            v = getattr(self, name)
            bad = ~torch.isfinite(v) & mask
            if bad.any():
                loc = tuple(int(i) for i in bad.nonzero()[0].tolist())
                raise ScenarioError(
                    f"{where}field '{name}' has non-finite value {v[loc].item()} at index {loc}"
                )
            # Invalid entries must also be finite (masks, not NaNs).
            bad = ~torch.isfinite(v)
            if bad.any():
                loc = tuple(int(i) for i in bad.nonzero()[0].tolist())
                raise ScenarioError(
                    f"{where}field '{name}' holds a non-finite value at masked index {loc}; "
                    "use the valid mask and fill with 0"
                )
        for name, mask in (
            ("agent_size", masks["agent_size"]),
            ("lane_width", masks["lane_width"]),
        ):
            v = getattr(self, name)
            bad = (v <= 0) & mask
            if bad.any():
                loc = tuple(int(i) for i in bad.nonzero()[0].tolist())
                raise ScenarioError(
                    f"{where}field '{name}' must be > 0, got {v[loc].item()} at index {loc}"
                )
        half = self.lane_half_width
        bad = (half < 0) & masks["lane_half_width"]
        if bad.any():
            loc = tuple(int(i) for i in bad.nonzero()[0].tolist())
            raise ScenarioError(
                f"{where}field 'lane_half_width' must be >= 0, got {half[loc].item()} at index {loc}"
            )
        rsize = self.region_box[..., 3:]
        bad = (rsize <= 0) & self.region_valid[..., None]
        if bad.any():
            loc = tuple(int(i) for i in bad.nonzero()[0].tolist())
            raise ScenarioError(
                f"{where}field 'region_box' length/width must be > 0 at index {loc}"
            )
        n_lanes = dims["L"]
        for name in INDEX_FIELDS:
            v = getattr(self, name)
            bad = (v < -1) | (v >= n_lanes)
            if bad.any():
                loc = tuple(int(i) for i in bad.nonzero()[0].tolist())
                raise ScenarioError(
                    f"{where}field '{name}' holds lane index {v[loc].item()} at {loc}, outside [-1, {n_lanes})"
                )
        types = self.agent_type
        bad = (types < 0) | (types > max(AgentType))
        if bad.any():
            loc = tuple(int(i) for i in bad.nonzero()[0].tolist())
            raise ScenarioError(
                f"{where}field 'agent_type' holds unknown code {types[loc].item()} at {loc}"
            )
        # Lane points are a prefix: valid points must be contiguous from index 0.
        lv = self.lane_valid.to(torch.int8)
        if (lv[..., 1:] > lv[..., :-1]).any():
            loc = tuple(int(i) for i in (lv[..., 1:] > lv[..., :-1]).nonzero()[0].tolist())
            raise ScenarioError(f"{where}field 'lane_valid' is not a prefix mask at {loc}")
        return self
