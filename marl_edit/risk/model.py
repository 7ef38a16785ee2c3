"""The anchor risk model: how many of the AV's M anchor trajectories stay safe.

An anchor is **safe** iff it exists and, at every future step k = 1..H (step 0, the AV at t_now,
is shared by all anchors and not checked, as in :func:`~marl_edit.sim.rollout.rollout`):

- the AV box (size ``scenario.agent_size[:, 0]``) overlaps no other agent's box at its logged
  state at t_now + k (steps where the agent is not valid, or past the logged window, are skipped),
- it overlaps no undrivable region (``region_box``),
- all four of its corners are on the drivable area (:func:`~marl_edit.geometry.lanes.on_road`).

Scores (``n_anchors`` = existing anchors, ``n_safe`` = safe anchors):

    risk               = 1 - n_safe / n_anchors                          in [0, 1]
    solvable           = n_safe > 0
    reward             = risk if solvable else unsolvable_penalty  (RiskConfig.unsolvable_penalty)
    time_weighted_risk = (1 / n_anchors) sum_{m unsafe} (1 - (k_m - 1) / H)     in [0, 1]

with k_m in 1..H the first unsafe step of anchor m: an anchor that fails at once weighs 1 (as in
``risk``), one that fails only at the last step weighs 1 / H; ``time_weighted_risk <= risk``.

Collision checks use the exact SAT (:func:`~marl_edit.sim.collision.overlap_with`). By default
(``RiskConfig.prefilter``) they run only on the (anchor, agent, time-window) triples whose swept
bounds meet: per window of ``window`` steps, the axis-aligned box of the centres +- the bounding
radius (half diagonal) of each trajectory, first against the union of a scenario's anchors, then
per anchor (:func:`sparse_hits`). Two boxes that overlap at a step have centres within the sum of
their radii, so the prefilter never drops a colliding pair; the result is identical to the dense
check (tested), only faster. The drivable-area test is ``lanes.on_road`` of the box corners, with
a bit-identical fast path where every lane is one straight segment (highway worlds).

Anchors depend only on the AV's state at t_now and the lanes; a caller that edits the other
agents can compute them once (:meth:`AnchorRisk.anchors`) and pass them to every call.

Entry checks (:func:`~marl_edit.scenario.checks.check_scenario`, one host sync per call):
:class:`AnchorRisk` and :func:`reward` raise :class:`~marl_edit.errors.InputError` naming the
field, index and value for a non-finite value in a valid entry (a NaN obstacle would otherwise
drop out of the collision test), a non-positive size, a lane index out of range, a bad ``dt`` or
``t_now``, an empty batch, an AV not valid at t_now, a scenario without a lane where the grid
anchors or the drivable-area test need one, and anchors of the wrong shape, batch, ``dt`` or
with non-finite states. Non-finite values under False masks are ignored (zeroed first).
"""

from __future__ import annotations

import dataclasses
import enum
import math

import torch

from marl_edit.config import ConfigError
from marl_edit.errors import InputError
from marl_edit.geometry import lanes as L
from marl_edit.geometry.broadphase import candidate_windows, swept_bounds
from marl_edit.risk.anchors import Anchors
from marl_edit.risk.grid import GridAnchorConfig, grid_anchors, virtual_lane_scenario
from marl_edit.risk.prototypes import default_prototypes_path, load_prototypes, place_prototypes
from marl_edit.scenario import Scenario
from marl_edit.scenario.checks import Condition, check_scenario, first_index
from marl_edit.sim.collision import overlap_with

__all__ = ["AnchorKind", "AnchorRisk", "RiskConfig", "RiskResult", "reward"]


class AnchorKind(enum.Enum):
    """Which anchors :class:`AnchorRisk` generates when none are passed."""

    GRID = "grid"
    """Lane keep / left / right x brake / hold / accelerate, on the scenario's lanes."""
    CLUSTERED = "clustered"
    """k-means prototypes of real train futures, placed at the AV's pose."""


@dataclasses.dataclass(frozen=True)
class RiskConfig:
    """Knobs of the anchor risk model."""

    anchor_kind: AnchorKind = AnchorKind.GRID
    anchors: GridAnchorConfig = GridAnchorConfig()
    """Grid anchors generated when none are passed (M = 9, H = 50 by default)."""
    prototypes: str | None = None
    """Clustered anchors' prototype file; None = the shipped NGSIM k = 9 prototypes."""
    unsolvable_penalty: float = -1.0
    """Reward of a scenario with no safe anchor (see :func:`reward`)."""
    road_margin: float = L.OFFROAD_MARGIN
    """Tolerance of the drivable-area test beyond the lane edges [m]."""
    check_road: bool = True
    """Leaving the drivable area makes an anchor unsafe."""
    check_regions: bool = True
    """Overlapping an undrivable region makes an anchor unsafe."""
    prefilter: bool = True
    """Run the SAT only where swept bounding boxes meet (exact; False = dense SAT)."""
    window: int = 5
    """Steps per swept bounding box of the prefilter."""
    max_pairs: int = 1 << 18
    """Box pairs (or road-test point-segment pairs / 8) evaluated at once; bounds memory."""

    def __post_init__(self):
        if self.window < 1:
            raise ConfigError(f"RiskConfig.window must be >= 1, got {self.window}")
        if self.max_pairs < 1:
            raise ConfigError(f"RiskConfig.max_pairs must be >= 1, got {self.max_pairs}")
        if not (math.isfinite(self.road_margin) and self.road_margin >= 0):
            raise ConfigError(f"RiskConfig.road_margin must be >= 0, got {self.road_margin}")
        if not math.isfinite(self.unsolvable_penalty):
            raise ConfigError(
                f"RiskConfig.unsolvable_penalty must be finite, got {self.unsolvable_penalty}"
            )


@dataclasses.dataclass(frozen=True)
class RiskResult:
    """Result of :class:`AnchorRisk` on B scenarios with M anchors over H steps."""

    safe: torch.Tensor
    """Anchor exists and stays safe over the horizon. Shape: [B, M]."""
    exists: torch.Tensor
    """Anchor is defined in that scenario. Shape: [B, M]."""
    n_safe: torch.Tensor
    """Number of safe anchors (long). Shape: [B]."""
    n_anchors: torch.Tensor
    """Number of existing anchors (long). Shape: [B]."""
    risk: torch.Tensor
    """1 - n_safe / n_anchors (1 where no anchor exists). Shape: [B]."""
    solvable: torch.Tensor
    """n_safe > 0. Shape: [B]."""
    first_unsafe_step: torch.Tensor
    """First step k in 1..H at which the anchor is unsafe, -1 if never (long). Shape: [B, M]."""
    time_weighted_risk: torch.Tensor
    """Time-weighted risk (module docstring), in [0, risk]. Shape: [B]."""
    hit_agent: torch.Tensor
    """Anchor overlaps some agent at some step. Shape: [B, M]."""
    hit_region: torch.Tensor
    """Anchor overlaps some undrivable region at some step. Shape: [B, M]."""
    off_road: torch.Tensor
    """A corner of the anchor's box leaves the drivable area at some step. Shape: [B, M]."""
    anchors: Anchors
    """The anchors that were checked."""

    def time_to_unsafe(self, dt: float | None = None) -> torch.Tensor:
        """first_unsafe_step * dt [s], +inf where the anchor stays safe. Shape: [B, M]."""
        dt = self.anchors.dt if dt is None else dt
        t = self.first_unsafe_step.to(self.risk.dtype) * dt
        return torch.where(self.first_unsafe_step >= 0, t, torch.full_like(t, torch.inf))


def reward(result: RiskResult, config: RiskConfig = RiskConfig()) -> torch.Tensor:
    """Final risk reward: risk where solvable, ``config.unsolvable_penalty`` where not. [B].

    Checks on entry (one host sync) that ``result.risk`` is finite and in [0, 1] and that
    ``result.solvable`` is a bool tensor of the same shape; raises InputError naming the field.
    """
    if not isinstance(result, RiskResult):
        raise InputError(
            f"reward: argument 'result' must be a RiskResult, got {type(result).__name__}"
        )
    if not isinstance(config, RiskConfig):
        raise InputError(
            f"reward: argument 'config' must be a RiskConfig, got {type(config).__name__}"
        )
    risk, solvable = result.risk, result.solvable
    if not (isinstance(risk, torch.Tensor) and risk.is_floating_point() and risk.dim() == 1):
        raise InputError(
            f"reward: field 'result.risk' must be a float tensor of shape [B], got {_describe(risk)}"
        )
    if not (
        isinstance(solvable, torch.Tensor)
        and solvable.dtype == torch.bool
        and solvable.shape == risk.shape
    ):
        raise InputError(
            f"reward: field 'result.solvable' must be a bool tensor of shape {list(risk.shape)}, got {_describe(solvable)}"
        )
    bad = ~((risk >= 0) & (risk <= 1))  # NaN compares False: caught too
    if bool(bad.any()):
        loc = first_index(bad)
        raise InputError(
            f"reward: field 'result.risk' is {risk[loc].item()!r} at index {loc}, outside [0, 1]"
        )
    return torch.where(solvable, risk, torch.full_like(risk, config.unsolvable_penalty))


def _describe(v) -> str:
    if isinstance(v, torch.Tensor):
        return f"{v.dtype} of shape {list(v.shape)}"
    return type(v).__name__


def _anchor_condition(anchors: Anchors, sc: Scenario, who: str) -> Condition:
    """Types, shapes, batch and dt of passed anchors (raised at once) and the finiteness of their
    states (a lazy condition of :func:`~marl_edit.scenario.checks.check_scenario`)."""
    if not isinstance(anchors, Anchors):
        raise InputError(
            f"{who}: argument 'anchors' must be an Anchors or None, got {type(anchors).__name__}"
        )
    state, exists = anchors.state, anchors.exists
    if not (
        isinstance(state, torch.Tensor)
        and state.is_floating_point()
        and state.dim() == 4
        and state.shape[-1] == 4
        and state.shape[2] >= 2
    ):
        raise InputError(
            f"{who}: field 'anchors.state' must be a float tensor of shape [B, M, H + 1, 4] with H >= 1, got {_describe(state)}"
        )
    b, m = state.shape[:2]
    if b != sc.batch_size:
        raise InputError(
            f"{who}: {b} anchor sets for {sc.batch_size} scenarios (field 'anchors.state' axis 0)"
        )
    if not (
        isinstance(exists, torch.Tensor)
        and exists.dtype == torch.bool
        and tuple(exists.shape) == (b, m)
    ):
        raise InputError(
            f"{who}: field 'anchors.exists' must be a bool tensor of shape [{b}, {m}], got {_describe(exists)}"
        )
    if len(anchors.names) != m:
        raise InputError(
            f"{who}: field 'anchors.names' has {len(anchors.names)} names for {m} anchors"
        )
    if not (isinstance(anchors.dt, float | int) and math.isclose(anchors.dt, sc.dt, rel_tol=1e-9)):
        raise InputError(
            f"{who}: field 'anchors.dt' is {anchors.dt!r}, the scenario's dt is {sc.dt!r}"
        )
    for name, v in (("anchors.state", state), ("anchors.exists", exists)):
        if v.device != sc.device:
            raise InputError(f"{who}: field '{name}' is on {v.device}, the scenario on {sc.device}")
    total = state.sum()  # finite iff every state is (or a huge sum overflowed: detail clears it)

    def detail() -> str | None:
        bad = ~torch.isfinite(state)
        if not bool(bad.any()):
            return None
        loc = first_index(bad)
        kind = "an existing" if bool(exists[loc[:2]]) else "a missing (exists = False)"
        return f"field 'anchors.state' has non-finite value {state[loc].item()!r} at index {loc}, {kind} anchor"

    return ~torch.isfinite(total), detail


# --------------------------------------------------------------------------- collision core
def _targets(sc: Scenario, horizon: int, regions: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """Boxes the AV must avoid at future steps 1..H: the other agents' logged boxes, then the
    regions (static). Steps past the logged window are invalid.

    Returns (boxes [B, K, H, 5], valid [B, K, H]) with K = N - 1 (+ R).
    """
    t0, t_end = sc.t_now + 1, min(sc.t_now + horizon + 1, sc.num_steps)
    h_log = max(0, t_end - t0)
    box = sc.agent_box[:, 1:, t0:t_end]  # [B, N - 1, h_log, 5]
    valid = sc.agent_valid[:, 1:, t0:t_end]
    if h_log < horizon:
        pad = horizon - h_log
        box = torch.cat([box, box.new_zeros(*box.shape[:2], pad, 5)], 2)
        valid = torch.cat([valid, valid.new_zeros(*valid.shape[:2], pad)], 2)
    if regions:
        b, r = sc.region_valid.shape
        box = torch.cat([box, sc.region_box[:, :, None].to(box).expand(b, r, horizon, 5)], 1)
        valid = torch.cat([valid, sc.region_valid[:, :, None].expand(b, r, horizon)], 1)
    return box, valid


def dense_hits(
    ego: torch.Tensor, targets: torch.Tensor, valid: torch.Tensor, max_pairs: int = 1 << 18
) -> torch.Tensor:
    """Exact SAT of every anchor box against every target box at the same step.

    Chunked over the batch so that at most about ``max_pairs`` pairs are live at once.
    Shape: ego [B, M, H, 5], targets [B, K, H, 5], valid [B, K, H] -> bool [B, M, K, H].
    """
    b, m, h, _ = ego.shape
    k = targets.shape[1]
    a = ego.transpose(1, 2)  # [B, H, M, 5]
    t = targets.transpose(1, 2)  # [B, H, K, 5]
    v = valid.transpose(1, 2)
    out = torch.empty(b, h, m, k, dtype=torch.bool, device=ego.device)
    step = max(1, max_pairs // max(1, h * m * k))
    for lo in range(0, b, step):
        hi = lo + step
        out[lo:hi] = overlap_with(a[lo:hi], t[lo:hi], v[lo:hi])
    return out.permute(0, 2, 3, 1)


def sparse_hits(
    ego: torch.Tensor,
    targets: torch.Tensor,
    valid: torch.Tensor,
    window: int = 5,
    max_pairs: int = 1 << 18,
    radius_ego: torch.Tensor | None = None,
    radius_targets: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """All overlapping (anchor box, target box) pairs at equal steps, by prefilter + exact SAT.

    1. Swept bounds (:func:`~marl_edit.geometry.broadphase.swept_bounds`) per window of ``window`` steps for every anchor and
       target; a target window is kept if it meets the union of the scenario's anchor windows,
       then each kept one is matched against every anchor's window.
    2. Each surviving (b, m, k, window) is expanded to its steps and tested exactly with
       :func:`~marl_edit.sim.collision.overlap_with`, at most ``max_pairs`` pairs at once.

    Overlapping boxes have centres within the sum of their bounding radii, so step 1 drops no
    overlapping pair. ``radius_ego`` [B, M] / ``radius_targets`` [B, K]: bounding radii
    (half diagonals) if known, else taken from the boxes' largest size over time.
    Shape: ego [B, M, H, 5], targets [B, K, H, 5], valid [B, K, H] -> indices (b, m, k, t) of the overlapping pairs, each [P] (long).
    """
    b, m, h, _ = ego.shape
    k = targets.shape[1]
    dev = ego.device
    ego_bounds = swept_bounds(ego, None, window, radius_ego)  # [B, M, W]
    target_bounds = swept_bounds(targets, valid, window, radius_targets)  # [B, K, W]
    cb, cm, ck, cw = candidate_windows(ego_bounds, target_bounds)
    # Expand each candidate window to its steps.
    t = (cw[:, None] * window + torch.arange(window, device=dev)).reshape(-1)
    cb, cm, ck = (c[:, None].expand(-1, window).reshape(-1) for c in (cb, cm, ck))
    if h % window:  # the last window is partial
        keep = t < h
        t, cb, cm, ck = t[keep], cb[keep], cm[keep], ck[keep]
    ego_flat = ego.reshape(b * m * h, 5)
    tgt_flat = targets.reshape(b * k * h, 5)
    val_flat = valid.reshape(b * k * h)
    found = []
    for lo in range(0, t.numel(), max_pairs):
        sl = slice(lo, lo + max_pairs)
        ia = (cb[sl] * m + cm[sl]) * h + t[sl]
        it = (cb[sl] * k + ck[sl]) * h + t[sl]
        hit = overlap_with(ego_flat[ia][:, None], tgt_flat[it][:, None], val_flat[it][:, None])
        found.append(hit[:, 0, 0].nonzero()[:, 0] + lo)
    sel = torch.cat(found) if found else torch.zeros(0, dtype=torch.long, device=dev)
    return cb[sel], cm[sel], ck[sel], t[sel]


def prefiltered_hits(
    ego: torch.Tensor,
    targets: torch.Tensor,
    valid: torch.Tensor,
    window: int = 5,
    max_pairs: int = 1 << 18,
) -> torch.Tensor:
    """:func:`sparse_hits` as a dense mask, equal to :func:`dense_hits`.

    Shape: ego [B, M, H, 5], targets [B, K, H, 5], valid [B, K, H] -> bool [B, M, K, H].
    """
    b, m, h, _ = ego.shape
    out = torch.zeros(b, m, targets.shape[1], h, dtype=torch.bool, device=ego.device)
    out[sparse_hits(ego, targets, valid, window, max_pairs)] = True
    return out


# --------------------------------------------------------------------------------- the model
class AnchorRisk:
    """``AnchorRisk(config)(scenario, anchors=None) -> RiskResult``.

    With ``anchors=None`` the grid anchors of ``config.anchors`` are generated for the scenario
    (:func:`~marl_edit.risk.grid.grid_anchors`); clustered anchors can be passed instead
    (:func:`~marl_edit.risk.prototypes.place_prototypes`). No Python loop runs over scenarios.
    """

    def __init__(self, config: RiskConfig = RiskConfig()):
        if not isinstance(config, RiskConfig):
            raise InputError(
                f"AnchorRisk: argument 'config' must be a RiskConfig, got {type(config).__name__}"
            )
        self.config = config
        self._prototypes = None

    def _check(
        self, scenario: Scenario, who: str, anchors: Anchors | None, need_road: bool
    ) -> Scenario:
        """The entry check (module docstring). Lanes are needed by the grid anchors (when they are
        generated) and by the drivable-area test (``need_road``)."""
        grid = anchors is None and self.config.anchor_kind is AnchorKind.GRID
        extra = () if anchors is None else lambda: (_anchor_condition(anchors, scenario, who),)
        return check_scenario(
            scenario, who, av_at_now=True, need_lanes=grid or need_road, extra=extra
        )

    def anchors(self, scenario: Scenario) -> Anchors:
        """The configured anchors (grid, or placed prototypes) for every scenario."""
        return self._anchors(self._check(scenario, "AnchorRisk.anchors", None, False))

    def _anchors(self, sc: Scenario) -> Anchors:
        if self.config.anchor_kind is AnchorKind.CLUSTERED:
            if self._prototypes is None:
                path = self.config.prototypes or default_prototypes_path()
                self._prototypes = load_prototypes(path)
            return place_prototypes(self._prototypes, sc)
        geometry = L.LaneGeometry.from_scenario(virtual_lane_scenario(sc))
        return grid_anchors(sc, self.config.anchors, geometry=geometry)

    def road_steps(self, scenario: Scenario, anchors: Anchors) -> torch.Tensor:
        """[B, M, H] bool: the steps at which each anchor's AV box leaves the drivable area
        (all False without ``check_road``). They depend only on the lanes, the anchors and the
        AV's size, none of which an edit changes: compute them once per base scenario and pass
        them to :meth:`__call__` (``road_step``) for every edited version of it."""
        cfg = self.config
        sc = self._check(scenario, "AnchorRisk.road_steps", anchors, cfg.check_road)
        ego = anchors.boxes(sc.agent_size[:, 0])[:, :, 1:]
        return self._road(sc, ego)

    def _road(self, sc: Scenario, ego: torch.Tensor) -> torch.Tensor:
        if not self.config.check_road:
            return torch.zeros(ego.shape[:3], dtype=torch.bool, device=ego.device)
        geometry = L.LaneGeometry.from_scenario(sc)
        return L.boxes_off_road(geometry, ego, self.config.road_margin, self.config.max_pairs)

    def __call__(
        self,
        scenario: Scenario,
        anchors: Anchors | None = None,
        road_step: torch.Tensor | None = None,
    ) -> RiskResult:
        """The risk of each scenario for its anchors (computed if None). ``road_step`` [B, M, H]
        bool: the anchors' off-road steps if known (:meth:`road_steps` of the same lanes,
        anchors and AV), which spares the costliest part; None computes them."""
        cfg = self.config
        sc = self._check(scenario, "AnchorRisk", anchors, cfg.check_road and road_step is None)
        if anchors is None:
            anchors = self._anchors(sc)
        h = anchors.horizon
        n_other = sc.num_agents - 1
        ego = anchors.boxes(sc.agent_size[:, 0])[:, :, 1:]  # [B, M, H, 5], steps 1..H
        if road_step is not None and (
            road_step.shape != ego.shape[:3] or road_step.dtype != torch.bool
        ):
            raise InputError(
                f"AnchorRisk: road_step must be a bool tensor of shape {list(ego.shape[:3])}, "
                f"got {tuple(road_step.shape)} {road_step.dtype}"
            )
        boxes, valid = _targets(sc, h, cfg.check_regions)
        boxes = boxes.to(ego)
        if cfg.prefilter:
            size = sc.agent_size.to(ego)  # [B, N, 2]
            if cfg.check_regions:
                size = torch.cat([size, sc.region_box[..., 3:].to(ego)], 1)
            radius = 0.5 * torch.sqrt((size**2).sum(-1))  # half diagonals [B, N (+ R)]
            hb, hm, hk, ht = sparse_hits(
                ego,
                boxes,
                valid,
                cfg.window,
                cfg.max_pairs,
                radius[:, :1].expand(-1, ego.shape[1]),
                radius[:, 1:],
            )
            agent_step = torch.zeros(ego.shape[:3], dtype=torch.bool, device=ego.device)
            region_step = torch.zeros_like(agent_step)
            is_agent = hk < n_other
            agent_step[hb[is_agent], hm[is_agent], ht[is_agent]] = True
            region_step[hb[~is_agent], hm[~is_agent], ht[~is_agent]] = True
        else:
            hits = dense_hits(ego, boxes, valid, cfg.max_pairs)  # [B, M, K, H]
            agent_step = hits[:, :, :n_other].any(2)  # [B, M, H]
            region_step = hits[:, :, n_other:].any(2)
        if road_step is None:
            road_step = self._road(sc, ego)
        road_step = road_step.to(agent_step.device)
        unsafe_step = agent_step | region_step | road_step
        unsafe = unsafe_step.any(-1)
        first = torch.where(
            unsafe,
            unsafe_step.to(torch.uint8).argmax(-1) + 1,
            torch.full_like(unsafe, -1, dtype=torch.long),
        )
        exists = anchors.exists
        safe = exists & ~unsafe
        n_safe = safe.sum(-1)
        n_anchors = exists.sum(-1)
        denom = n_anchors.clamp(min=1).to(ego.dtype)
        risk = torch.where(n_anchors > 0, 1 - n_safe.to(ego.dtype) / denom, torch.ones_like(denom))
        weight = torch.where(
            unsafe & exists, 1 - (first - 1).to(ego.dtype) / h, torch.zeros_like(ego[..., 0, 0])
        )
        time_weighted_risk = torch.where(
            n_anchors > 0, weight.sum(-1) / denom, torch.ones_like(denom)
        )
        return RiskResult(
            safe=safe,
            exists=exists,
            n_safe=n_safe,
            n_anchors=n_anchors,
            risk=risk,
            solvable=n_safe > 0,
            first_unsafe_step=first,
            time_weighted_risk=time_weighted_risk,
            hit_agent=agent_step.any(-1),
            hit_region=region_step.any(-1),
            off_road=road_step.any(-1),
            anchors=anchors,
        )
