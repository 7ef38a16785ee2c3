"""Anchor trajectories of the AV: the M futures the risk model checks for safety.

Two families, as in the paper:

- **Grid anchors** (:func:`grid_anchors`): lane keep / change left / change right crossed with
  constant-acceleration speed profiles (brake, hold, accelerate by default: 3 x 3 = 9). They are
  kinematically feasible: each one is rolled out with the kinematic bicycle
  (:func:`~marl_edit.sim.kinematics.bicycle_step`) steered by highway-env's lateral controller
  (:func:`~marl_edit.sim.controllers.steering_control`) along the actual lane polylines of each
  scenario, batched over the B scenarios and M anchors (the only Python loop is over time).
- **Clustered anchors** (:func:`kmeans` + :func:`place_prototypes`): k-means prototypes of real AV
  futures expressed in the AV's frame at ``t_now``, placed back into each scenario's world frame.

A lane change towards a neighbour lane that does not exist is still rolled out, towards a
*virtual* lane: the AV's current lane shifted by one lane width off the road on that side. The
anchor is marked ``exists = False`` (the risk model neither counts it nor calls it safe), and its
trajectory leaves the drivable area by construction, so it is unsafe even to a reader that ignores
the mask.

Frame: the project's (highway-env's), y to the driver's right, yaw from +x towards +y. The AV's
frame at ``t_now`` has x along the AV's heading and y to its right, obtained from the world frame
by the same rotation convention (p_ego = R(-yaw) (p - p_av)).
"""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Sequence

import torch

from marl_edit.scenario import Scenario
from marl_edit.sim import controllers as C
from marl_edit.sim import lanes as L
from marl_edit.sim.kinematics import MAX_SPEED, bicycle_step

__all__ = [
    "Anchors",
    "GridAnchorConfig",
    "KMeansResult",
    "Lateral",
    "ego_futures",
    "grid_anchors",
    "kmeans",
    "place_prototypes",
    "virtual_lane_scenario",
]


class Lateral(enum.IntEnum):
    """Lateral manoeuvre of a grid anchor."""

    KEEP = 0
    LEFT = 1
    RIGHT = 2


@dataclasses.dataclass(frozen=True)
class GridAnchorConfig:
    """Grid anchors = ``lateral`` x ``accelerations`` (lateral-major order)."""

    lateral: tuple[Lateral, ...] = (Lateral.KEEP, Lateral.LEFT, Lateral.RIGHT)
    """Lateral options; anchor m has lateral option m // len(accelerations)."""
    accelerations: tuple[float, ...] = (-4.0, 0.0, 2.0)
    """Constant longitudinal accelerations [m/s^2]: brake, hold, accelerate."""
    horizon: int = 50
    """Future steps H (5 s at dt = 0.1 s)."""
    max_speed: float = MAX_SPEED
    """Speed cap of the accelerating profiles [m/s] (speed is also clamped at 0)."""

    def __post_init__(self):
        lat = tuple(Lateral(x) for x in self.lateral)
        object.__setattr__(self, "lateral", lat)
        object.__setattr__(self, "accelerations", tuple(float(a) for a in self.accelerations))
        if not lat or not self.accelerations:
            raise ValueError("GridAnchorConfig: lateral and accelerations must be non-empty")
        if len(set(lat)) != len(lat):
            raise ValueError(f"GridAnchorConfig.lateral has duplicates: {lat}")
        if self.horizon < 1:
            raise ValueError(f"GridAnchorConfig.horizon must be >= 1, got {self.horizon}")
        if not self.max_speed > 0:
            raise ValueError(f"GridAnchorConfig.max_speed must be > 0, got {self.max_speed}")

    @property
    def num_anchors(self) -> int:
        return len(self.lateral) * len(self.accelerations)

    @property
    def names(self) -> tuple[str, ...]:
        """``"keep:-4.0"``, ``"left:+2.0"``, ... in anchor order."""
        return tuple(
            f"{lat.name.lower()}:{a:+.1f}" for lat in self.lateral for a in self.accelerations
        )


@dataclasses.dataclass(frozen=True)
class Anchors:
    """M anchor trajectories of the AV in each of B scenarios. H = horizon steps."""

    state: torch.Tensor
    """AV states (x, y, yaw, speed) [m, m, rad, m/s]; step 0 = the AV at t_now.
    Shape: [B, M, H + 1, 4]."""
    exists: torch.Tensor
    """False for anchors that are not defined in that scenario (a lane change towards a missing
    neighbour lane). Shape: [B, M]."""
    names: tuple[str, ...]
    """Label of each anchor. Length M."""
    dt: float
    """Time step [s]."""
    target_lane: torch.Tensor | None = None
    """Lane followed at t_now (grid anchors): an index < L, or a virtual lane (>= L, see
    :func:`virtual_lane_scenario`); None for clustered anchors. Shape: [B, M]."""

    @property
    def valid(self) -> torch.Tensor:
        """Alias of :attr:`exists`. Shape: [B, M]."""
        return self.exists

    @property
    def batch_size(self) -> int:
        return self.state.shape[0]

    @property
    def num_anchors(self) -> int:
        return self.state.shape[1]

    @property
    def horizon(self) -> int:
        return self.state.shape[2] - 1

    def boxes(self, size: torch.Tensor) -> torch.Tensor:
        """Oriented boxes (x, y, yaw, length, width) of the AV of size ``size`` [B, 2] [m].

        Shape: [B, M, H + 1, 5].
        """
        b, m, h1, _ = self.state.shape
        size = size.to(self.state)[:, None, None, :].expand(b, m, h1, 2)
        return torch.cat([self.state[..., :3], size], -1)

    def index(self, idx: Sequence[int] | torch.Tensor) -> Anchors:
        """Select scenarios along the batch axis."""
        sel = torch.as_tensor(idx, dtype=torch.long, device=self.state.device).reshape(-1)
        tl = None if self.target_lane is None else self.target_lane.index_select(0, sel)
        return dataclasses.replace(
            self,
            state=self.state.index_select(0, sel),
            exists=self.exists.index_select(0, sel),
            target_lane=tl,
        )


def _av_start(sc: Scenario, caller: str) -> torch.Tensor:
    """The AV's state (x, y, yaw, speed) at t_now; every scenario's AV must be valid there. [B, 4]."""
    ok = sc.agent_valid[:, 0, sc.t_now]
    if not bool(ok.all()):
        bad = int((~ok).nonzero()[0, 0])
        raise ValueError(
            f"{caller}: the AV (agent 0) is not valid at t_now={sc.t_now} in scenario {bad}"
        )
    return sc.state_at(sc.t_now)[:, 0]


# ------------------------------------------------------------------------------ grid anchors
def _point_normals(sc: Scenario) -> torch.Tensor:
    """Unit lateral normals (-sin h, cos h) at each polyline point, h the mean heading of the
    adjacent real segments (driver's right in the y-right frame). Shape: [B, L, P, 2]."""
    xy, pv = sc.lane_xy, sc.lane_valid
    seg = xy[:, :, 1:] - xy[:, :, :-1]
    seg_valid = (pv[:, :, 1:] & pv[:, :, :-1])[..., None]
    d = seg / seg.norm(dim=-1, keepdim=True).clamp(min=1e-9) * seg_valid  # [B, L, Q, 2]
    zero = torch.zeros_like(d[:, :, :1])
    tangent = torch.cat([zero, d], 2) + torch.cat([d, zero], 2)  # previous + next segment
    tangent = tangent / tangent.norm(dim=-1, keepdim=True).clamp(min=1e-9)
    return torch.stack([-tangent[..., 1], tangent[..., 0]], -1)


def virtual_lane_scenario(sc: Scenario) -> Scenario:
    """The scenario's lanes plus two shifted copies of every lane, as lane-following targets.

    Lane ``i < L`` is the real lane; ``L + i`` is lane i shifted one lane width to the driver's
    left (towards -lat), ``2 L + i`` one width to the right (each point moved along the mean
    normal of its two segments). The copies keep the lane's width, speed limit and successors
    (shifted the same way); the left copy's right neighbour and the right copy's left neighbour
    are the real lane, whose own neighbours are unchanged. Only the lane fields are replaced.
    Shape: lanes [B, L, ...] -> [B, 3 L, ...].
    """
    n = sc.num_lanes
    shift = (sc.lane_width[:, :, None, None] * _point_normals(sc)) * sc.lane_valid[..., None]
    xy = torch.cat([sc.lane_xy, sc.lane_xy - shift, sc.lane_xy + shift], 1)

    def moved(idx: torch.Tensor, k: int) -> torch.Tensor:
        return torch.where(idx >= 0, idx + k * n, idx)

    ids = torch.arange(n, device=sc.device).expand(sc.batch_size, n)
    none = torch.full_like(ids, -1)
    return sc.replace(
        lane_xy=xy,
        lane_valid=sc.lane_valid.repeat(1, 3, 1),
        lane_width=sc.lane_width.repeat(1, 3),
        lane_speed_limit=sc.lane_speed_limit.repeat(1, 3),
        lane_left=torch.cat([sc.lane_left, none, ids], 1),
        lane_right=torch.cat([sc.lane_right, ids, none], 1),
        lane_succ=torch.cat([sc.lane_succ, moved(sc.lane_succ, 1), moved(sc.lane_succ, 2)], 1),
    )


def constant_accel_command(
    speed: torch.Tensor, accel: torch.Tensor, dt: float, max_speed: float
) -> torch.Tensor:
    """Acceleration that follows ``accel`` while keeping the next speed in [0, max_speed].

    a_cmd = clip(a, -v / dt, (v_max - v) / dt), the bounds relaxed to 0 where v is already
    outside [0, v_max] (hold, never jump back). Shape: broadcast of speed and accel.
    """
    lo = torch.clamp(-speed / dt, max=0.0)
    hi = torch.clamp((max_speed - speed) / dt, min=0.0)
    return torch.minimum(torch.maximum(accel, lo), hi)


def grid_anchors(
    scenario: Scenario,
    config: GridAnchorConfig = GridAnchorConfig(),
    *,
    geometry: L.LaneGeometry | None = None,
    ego_lane: torch.Tensor | None = None,
) -> Anchors:
    """Roll out the grid anchors of the AV (agent 0) from its state at ``t_now``.

    Each anchor follows a target lane (the AV's lane at t_now, its ``lane_left`` or ``lane_right``,
    or a virtual lane one width off the road where that neighbour is missing) with highway-env's
    steering controller, switching to the lane's first successor near its end (``follow_road``),
    and applies its constant acceleration (speed clamped to [0, max_speed]) through the kinematic
    bicycle. ``geometry`` (of :func:`virtual_lane_scenario`) and ``ego_lane`` [B] (the AV's lane,
    default: :func:`~marl_edit.sim.lanes.closest_lane` with heading) may be passed to skip their
    computation.

    Returns :class:`Anchors` with state [B, M, H + 1, 4], M = len(lateral) * len(accelerations).
    """
    sc = scenario
    b, n_lanes = sc.batch_size, sc.num_lanes
    dev, dtype = sc.device, sc.dtype
    n_lat, n_lon = len(config.lateral), len(config.accelerations)
    m = n_lat * n_lon
    start = _av_start(sc, "grid_anchors")  # [B, 4]
    if ego_lane is None:
        real = L.LaneGeometry.from_scenario(sc)
        ego_lane = L.closest_lane(real, start[:, None, :2], start[:, None, 2])[:, 0]
    if geometry is None:
        geometry = L.LaneGeometry.from_scenario(virtual_lane_scenario(sc))
    if geometry.lane_length.shape[1] != 3 * n_lanes:
        raise ValueError(
            "grid_anchors: geometry must be built from virtual_lane_scenario(scenario) "
            f"({3 * n_lanes} lanes), got {geometry.lane_length.shape[1]} lanes"
        )

    left = L._gather_lane(sc.lane_left, ego_lane[:, None])[:, 0]
    right = L._gather_lane(sc.lane_right, ego_lane[:, None])[:, 0]
    targets, exists = [], []
    for lat in config.lateral:
        if lat == Lateral.KEEP:
            tgt, ok = ego_lane, torch.ones_like(ego_lane, dtype=torch.bool)
        elif lat == Lateral.LEFT:
            tgt, ok = torch.where(left >= 0, left, ego_lane + n_lanes), left >= 0
        else:
            tgt, ok = torch.where(right >= 0, right, ego_lane + 2 * n_lanes), right >= 0
        targets += [tgt] * n_lon
        exists += [ok] * n_lon
    target = torch.stack(targets, 1)  # [B, M]
    exists_t = torch.stack(exists, 1)
    accel = torch.tensor(config.accelerations, dtype=dtype, device=dev).repeat(n_lat)  # [M]
    accel = accel.expand(b, m)

    succ = torch.cat(  # successors of real and virtual lanes, as in virtual_lane_scenario
        [sc.lane_succ]
        + [
            torch.where(sc.lane_succ >= 0, sc.lane_succ + k * n_lanes, sc.lane_succ) for k in (1, 2)
        ],
        1,
    )
    state = start[:, None, :].expand(b, m, 4).contiguous()
    lane = target
    out = [state]
    has_succ = bool((sc.lane_succ >= 0).any())  # one sync; a straight highway has none
    for _ in range(config.horizon):
        if has_succ:
            lane = C.follow_road(geometry, succ, lane, state[..., :2])
        steer = C.steering_control(geometry, lane, state)
        acc = constant_accel_command(state[..., 3], accel, sc.dt, config.max_speed)
        state = bicycle_step(state, acc, steer, sc.dt)
        out.append(state)
    return Anchors(
        state=torch.stack(out, 2),
        exists=exists_t,
        names=config.names,
        dt=sc.dt,
        target_lane=target,
    )


# ------------------------------------------------------------------------- clustered anchors
def ego_futures(scenario: Scenario, horizon: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The AV's logged future in its own frame at t_now, the input of :func:`kmeans`.

    p_ego(k) = R(-yaw_0) (p(t_now + k) - p(t_now)), yaw_ego(k) = wrap(yaw(t_now + k) - yaw_0),
    k = 1..H. Returns (future [B, H, 3] as (x, y, yaw), valid [B]: every step observed).
    """
    sc = scenario
    t0 = sc.t_now
    if t0 + horizon >= sc.num_steps:
        raise ValueError(
            f"ego_futures: t_now + horizon = {t0 + horizon} is past the last step {sc.num_steps - 1}"
        )
    xy = sc.agent_xy[:, 0, t0 + 1 : t0 + horizon + 1] - sc.agent_xy[:, 0, t0, None]
    yaw0 = sc.agent_yaw[:, 0, t0, None]
    c, s = torch.cos(yaw0), torch.sin(yaw0)
    ex = c * xy[..., 0] + s * xy[..., 1]
    ey = -s * xy[..., 0] + c * xy[..., 1]
    eyaw = C.wrap_to_pi(sc.agent_yaw[:, 0, t0 + 1 : t0 + horizon + 1] - yaw0)
    valid = sc.agent_valid[:, 0, t0 : t0 + horizon + 1].all(-1)
    return torch.stack([ex, ey, eyaw], -1), valid


@dataclasses.dataclass(frozen=True)
class KMeansResult:
    """Result of :func:`kmeans` on S samples of shape [H, D]."""

    centers: torch.Tensor
    """Prototype trajectories (cluster means; a yaw channel is a circular mean). Shape: [M, H, D]."""
    labels: torch.Tensor
    """Cluster of each sample. Shape: [S]."""
    inertia: float
    """Sum of squared distances of the samples to their centres (xy channels) [m^2]."""
    counts: torch.Tensor
    """Samples per cluster. Shape: [M]."""


def _kmeans_pp_init(x: torch.Tensor, k: int, generator: torch.Generator) -> torch.Tensor:
    """k-means++ seeding: first centre uniform, then each next one drawn with probability
    proportional to D(x)^2, the squared distance to the nearest chosen centre. x [S, F] -> [k, F]."""
    s = x.shape[0]
    first = torch.randint(s, (1,), generator=generator, device=generator.device).to(x.device)
    centers = [x[first[0]]]
    d2 = ((x - centers[0]) ** 2).sum(-1)
    for _ in range(1, k):
        total = d2.sum()
        if total <= 0:  # fewer distinct points than k: take any point not chosen yet (duplicates)
            probs = torch.ones_like(d2)
        else:
            probs = d2 / total
        nxt = torch.multinomial(probs.to(generator.device), 1, generator=generator).to(x.device)
        centers.append(x[nxt[0]])
        d2 = torch.minimum(d2, ((x - centers[-1]) ** 2).sum(-1))
    return torch.stack(centers)


def kmeans(
    futures: torch.Tensor,
    k: int = 9,
    *,
    generator: torch.Generator | None = None,
    seed: int = 0,
    n_init: int = 4,
    max_iter: int = 100,
    valid: torch.Tensor | None = None,
) -> KMeansResult:
    """Seeded k-means (Lloyd's algorithm, k-means++ seeding) over future trajectories.

    Distance = squared Euclidean over the flattened (x, y) positions of all H steps; a third
    channel (yaw) is not part of the distance, and the prototype yaw is the circular mean of its
    members' yaw. An empty cluster is re-seeded at the sample farthest from its centre. The best
    of ``n_init`` seedings (lowest inertia) is returned. All draws come from ``generator`` (or a
    CPU generator seeded with ``seed``), so the result is reproducible.

    Shape: futures [S, H, D] with D = 2 (x, y) or 3 (x, y, yaw), valid bool [S] or None
    -> centers [k, H, D].
    """
    if futures.dim() != 3 or futures.shape[-1] not in (2, 3):
        raise ValueError(f"kmeans: futures must have shape [S, H, 2|3], got {tuple(futures.shape)}")
    if valid is not None:
        futures = futures[valid.to(torch.bool)]
    s, h, d = futures.shape
    if s < k:
        raise ValueError(f"kmeans: need at least k = {k} samples, got {s}")
    if generator is None:
        generator = torch.Generator().manual_seed(seed)
    x = futures[..., :2].reshape(s, h * 2).to(torch.float64)
    best = None
    for _ in range(max(1, n_init)):
        centers = _kmeans_pp_init(x, k, generator)
        labels = None
        for _ in range(max_iter):
            d2 = torch.cdist(x, centers).pow(2)  # [S, k]
            new = d2.argmin(-1)
            counts = torch.bincount(new, minlength=k)
            for j in (counts == 0).nonzero().flatten().tolist():  # re-seed empty clusters
                far = d2.gather(1, new[:, None])[:, 0].argmax()
                new[far] = j
                d2[far] = 0
                counts = torch.bincount(new, minlength=k)
            sums = torch.zeros_like(centers).index_add_(0, new, x)
            centers = sums / counts[:, None].to(x)
            if labels is not None and torch.equal(new, labels):
                break
            labels = new
        labels = torch.cdist(x, centers).pow(2).argmin(-1)
        inertia = float(((x - centers[labels]) ** 2).sum())
        if best is None or inertia < best[0]:
            best = (inertia, centers, labels)
    inertia, centers, labels = best
    counts = torch.bincount(labels, minlength=k)
    out = centers.reshape(k, h, 2)
    if d == 3:
        yaw = futures[..., 2].to(torch.float64)
        sin = torch.zeros(k, h, dtype=torch.float64, device=x.device).index_add_(
            0, labels, torch.sin(yaw)
        )
        cos = torch.zeros_like(sin).index_add_(0, labels, torch.cos(yaw))
        out = torch.cat([out, torch.atan2(sin, cos)[..., None]], -1)
    return KMeansResult(out.to(futures.dtype), labels, inertia, counts)


def place_prototypes(
    prototypes: torch.Tensor,
    scenario: Scenario,
    names: Sequence[str] | None = None,
) -> Anchors:
    """Ego-frame prototype futures placed at the AV's pose at t_now in every scenario.

    p(k) = p_av + R(yaw_av) p_ego(k) for k = 1..H, p(0) = p_av. Heading: the prototype's yaw
    channel plus yaw_av if it has one, else the direction of the displacement p(k) - p(k-1)
    (kept from the previous step where the displacement is under 1 cm). Speed:
    v(k) = |p(k) - p(k-1)| / dt; step 0 keeps the AV's logged state.

    Shape: prototypes [M, H, 2|3] -> Anchors.state [B, M, H + 1, 4] (all anchors exist).
    """
    sc = scenario
    m, h, d = prototypes.shape
    start = _av_start(sc, "place_prototypes")  # [B, 4]
    proto = prototypes.to(device=sc.device, dtype=sc.dtype)
    x0, y0, yaw0 = start[:, 0, None, None], start[:, 1, None, None], start[:, 2, None, None]
    c, s = torch.cos(yaw0), torch.sin(yaw0)
    px, py = proto[None, ..., 0], proto[None, ..., 1]  # [1, M, H]
    x = torch.cat([x0.expand(-1, m, 1), x0 + c * px - s * py], -1)  # [B, M, H + 1]
    y = torch.cat([y0.expand(-1, m, 1), y0 + s * px + c * py], -1)
    dx, dy = x[..., 1:] - x[..., :-1], y[..., 1:] - y[..., :-1]
    step = torch.hypot(dx, dy)
    speed = torch.cat([start[:, 3, None, None].expand(-1, m, 1), step / sc.dt], -1)
    if d == 3:
        yaw = C.wrap_to_pi(yaw0 + proto[None, ..., 2])
    else:
        yaw = torch.atan2(dy, dx)
        moving = step > 1e-2
        # Carry the last heading forward over (near-)stationary steps: index of the last moving
        # step at or before k (-1 = none yet -> the AV's heading at t_now).
        k = torch.arange(h, device=sc.device).expand_as(yaw)
        last = torch.where(moving, k, torch.full_like(k, -1)).cummax(-1).values
        held = yaw.gather(-1, last.clamp(min=0))
        yaw = torch.where(last >= 0, held, yaw0.expand_as(yaw))
    yaw = torch.cat([start[:, 2, None, None].expand(-1, m, 1), yaw], -1)
    state = torch.stack([x, y, yaw, speed], -1)
    if names is None:
        names = tuple(f"cluster:{i}" for i in range(m))
    if len(names) != m:
        raise ValueError(f"place_prototypes: {len(names)} names for {m} prototypes")
    exists = torch.ones(sc.batch_size, m, dtype=torch.bool, device=sc.device)
    return Anchors(state=state, exists=exists, names=tuple(names), dt=sc.dt)


# ------------------------------------------------------------------------- fitted prototypes
PROTOTYPE_FORMAT = "marl-edit-anchor-prototypes"


def fit_prototypes(
    windows: Scenario, k: int = 9, *, horizon: int = 50, seed: int = 0, min_speed: float = 1.0
) -> KMeansResult:
    """k-means prototypes of real futures: agent 0 of each window, in its frame at t_now.

    Windows whose agent 0 is slower than ``min_speed`` at t_now are skipped (a parked car's
    future says nothing about how an AV can move). Fit on *train* windows only.
    """
    fut, ok = ego_futures(windows, horizon)
    ok = ok & (windows.agent_speed[:, 0, windows.t_now] >= min_speed)
    return kmeans(fut, k, seed=seed, valid=ok)


def save_prototypes(path, result: KMeansResult, *, fitted_on: str, seed: int) -> None:
    """Write prototypes as a dict of tensors + strings (loads with ``weights_only=True``)."""
    import os
    from pathlib import Path

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    order = torch.argsort(result.centers[:, -1, 0])  # slowest (shortest) first
    blob = {
        "format": PROTOTYPE_FORMAT,
        "version": 1,
        "fitted_on": fitted_on,
        "seed": seed,
        "centers": result.centers[order].float().contiguous(),
        "counts": result.counts[order].contiguous(),
    }
    tmp = path.with_name(path.name + ".tmp")
    torch.save(blob, tmp)
    os.replace(tmp, path)


def load_prototypes(path) -> torch.Tensor:
    """Prototypes [M, H, D] from :func:`save_prototypes`; clear errors naming file and field."""
    from pathlib import Path

    path = Path(path)
    try:
        blob = torch.load(path, weights_only=True, map_location="cpu")
    except FileNotFoundError:
        raise ValueError(f"{path}: no such anchor prototype file") from None
    except Exception as e:  # noqa: BLE001 - torch raises many types for corrupt files
        raise ValueError(f"{path}: not a readable anchor prototype file ({e})") from None
    if not isinstance(blob, dict) or blob.get("format") != PROTOTYPE_FORMAT:
        got = blob.get("format") if isinstance(blob, dict) else type(blob).__name__
        raise ValueError(f"{path}: field 'format' is {got!r}, expected {PROTOTYPE_FORMAT!r}")
    centers = blob.get("centers")
    if (
        not isinstance(centers, torch.Tensor)
        or centers.dim() != 3
        or centers.shape[-1] not in (2, 3)
    ):
        raise ValueError(f"{path}: field 'centers' must be a [M, H, 2|3] tensor")
    if not torch.isfinite(centers).all():
        raise ValueError(f"{path}: field 'centers' holds non-finite values")
    return centers


def default_prototypes_path():
    """The shipped prototypes (k = 9, fitted on NGSIM train/ windows by
    ``marl-edit pretrain anchors``)."""
    from pathlib import Path

    return Path(__file__).resolve().parent.parent / "assets" / "anchors_ngsim_k9.pt"
