"""Agent-centric features for the plausibility models, from a Scenario batch in any frame.

For each scenario b and its target agent a = agent_index[b], everything is moved to the agent's
frame at ``t_now`` (origin at the agent's position, +x along its yaw; the project's y-right
convention is kept):

    p' = R(-psi_0) (p - p_0),   psi' = psi - psi_0,   R(-psi) = [[c, s], [-s, c]]

with (p_0, psi_0) the agent's position and yaw at ``t_now``. Every feature below is computed in
that frame, so the models are invariant to translating or rotating the input scenario (up to float
rounding). What is extracted:

- ``hist``: the target's own history t_now - h .. t_now (h = ``history_steps``), per step
  (x, y, cos psi', sin psi', speed, valid). Steps before the scenario's first step are invalid.
- ``agents``: the ``max_agents`` other agents closest to the target over the history (and within
  ``agent_radius``), each a polyline of its history steps with (x, y, cos, sin, speed, length,
  width, relative time, valid).
- ``lanes``: the ``max_lanes`` lanes closest to the target at t_now (distance to the polyline),
  each resampled at ``lane_points`` points of equal arc-length spacing from ``lane_back`` metres
  behind to ``lane_ahead`` metres ahead of the target's projection on the lane (points beyond the
  lane's ends are invalid), with (x, y, tangent cos, tangent sin, width, valid). Resampling makes
  the tokens independent of how densely a source samples its polylines (highway-env's straight
  lanes have two points a kilometre apart, NGSIM lanelets a point every few metres).
- ``future``: the target's positions at t_now + 1 .. t_now + H in the agent frame [m] with their
  validity (steps past the scenario's end are invalid), and ``disp``: per-step displacements
  d_t = x_t - x_{t-1} (x_0 = the origin), valid where both ends are valid.

Scales (:data:`POS_SCALE`, :data:`SPEED_SCALE`) bring inputs to O(1); outputs stay in SI units.
Everything is batched; no Python loop runs over samples.
"""

from __future__ import annotations

import dataclasses
import math

import torch

from marl_edit.geometry import rotate
from marl_edit.scenario import Scenario

POS_SCALE = 20.0
"""Positions are divided by this before entering a network [m]."""
SPEED_SCALE = 10.0
"""Speeds are divided by this before entering a network [m/s]."""
LENGTH_SCALE = 5.0
"""Box lengths are divided by this [m]."""
WIDTH_SCALE = 2.0
"""Box and lane widths are divided by this [m]."""

HIST_DIM = 6
"""Per-step features of the target's history."""
AGENT_DIM = 9
"""Per-step features of another agent's history."""
LANE_DIM = 6
"""Per-point features of a resampled lane."""


@dataclasses.dataclass(frozen=True)
class FeatureConfig:
    """What context the plausibility models see."""

    history_steps: int = 10
    """Steps of history before t_now (1 s at 10 Hz)."""
    horizon: int = 50
    """Future steps scored and sampled (5 s at 10 Hz)."""
    max_agents: int = 12
    """Other agents kept, the closest to the target over its history."""
    agent_stride: int = 2
    """Other agents' histories are sampled every this many steps (t_now, t_now - stride, ...)."""
    agent_radius: float = 60.0
    """Agents farther than this from the target at every history step are dropped [m]."""
    max_lanes: int = 12
    """Lanes kept, the closest to the target at t_now."""
    lane_points: int = 10
    """Points per resampled lane polyline."""
    lane_back: float = 10.0
    """Resampled lanes start this far behind the target's projection [m]."""
    lane_ahead: float = 60.0
    """... and end this far ahead of it [m]."""

    def __post_init__(self):
        if self.history_steps < 1 or self.horizon < 1:
            raise ValueError(
                f"history_steps and horizon must be >= 1, got {self.history_steps}, {self.horizon}"
            )
        if self.agent_stride < 1 or self.agent_stride > self.history_steps:
            raise ValueError(f"agent_stride must be in [1, history_steps], got {self.agent_stride}")
        if self.max_agents < 1 or self.max_lanes < 1 or self.lane_points < 2:
            raise ValueError(
                "max_agents, max_lanes >= 1 and lane_points >= 2 required, got "
                f"{self.max_agents}, {self.max_lanes}, {self.lane_points}"
            )
        if not (self.agent_radius > 0 and self.lane_back >= 0 and self.lane_ahead > 0):
            raise ValueError(
                "agent_radius > 0, lane_back >= 0 and lane_ahead > 0 required, got "
                f"{self.agent_radius}, {self.lane_back}, {self.lane_ahead}"
            )


@dataclasses.dataclass(frozen=True)
class AgentFeatures:
    """Network inputs for one target agent per scenario. Shapes documented per field."""

    hist: torch.Tensor
    """Target history features (scaled). Shape: [B, Th, HIST_DIM], Th = history_steps + 1."""
    hist_valid: torch.Tensor
    """Shape: [B, Th]."""
    size: torch.Tensor
    """Target box (length, width), scaled. Shape: [B, 2]."""
    agents: torch.Tensor
    """Other agents' history polylines (scaled). Shape: [B, Ka, Ta, AGENT_DIM], Ta = the
    history steps t_now, t_now - stride, ... (oldest first)."""
    agents_valid: torch.Tensor
    """Shape: [B, Ka, Ta]."""
    lanes: torch.Tensor
    """Resampled lane polylines (scaled). Shape: [B, Kl, M, LANE_DIM]."""
    lanes_valid: torch.Tensor
    """Shape: [B, Kl, M]."""
    future: torch.Tensor
    """Target future positions in the agent frame [m]. Shape: [B, H, 2]."""
    future_valid: torch.Tensor
    """Shape: [B, H]."""
    disp: torch.Tensor
    """Per-step future displacements d_t = x_t - x_{t-1} [m], 0 where invalid. Shape: [B, H, 2]."""
    disp_valid: torch.Tensor
    """Shape: [B, H]."""
    last_disp: torch.Tensor
    """Last history displacement x_now - x_{now-1} [m] (0 if invalid). Shape: [B, 2]."""
    origin: torch.Tensor
    """(x, y, yaw) of the agent frame in the scenario frame. Shape: [B, 3]."""
    dt: float

    @property
    def batch_size(self) -> int:
        return self.hist.shape[0]

    def index(self, idx: torch.Tensor) -> AgentFeatures:
        """Rows ``idx`` (LongTensor) of every tensor field."""
        out = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            out[f.name] = v.index_select(0, idx) if isinstance(v, torch.Tensor) else v
        return AgentFeatures(**out)

    @staticmethod
    def cat(items: list[AgentFeatures]) -> AgentFeatures:
        """Concatenate along the batch axis (all items come from one FeatureConfig)."""
        out = {}
        for f in dataclasses.fields(AgentFeatures):
            vals = [getattr(x, f.name) for x in items]
            out[f.name] = torch.cat(vals, 0) if isinstance(vals[0], torch.Tensor) else vals[0]
        return AgentFeatures(**out)

    def to(
        self, device: torch.device | str | None = None, dtype: torch.dtype | None = None
    ) -> AgentFeatures:
        """Move to a device; ``dtype`` converts the float fields only."""
        out = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, torch.Tensor):
                v = v.to(device) if device is not None else v
                if dtype is not None and v.is_floating_point():
                    v = v.to(dtype)
            out[f.name] = v
        return AgentFeatures(**out)


def as_agent_index(agent_index: int | torch.Tensor, batch: int, device) -> torch.Tensor:
    """An int or LongTensor[B] -> LongTensor[B] on ``device``."""
    if isinstance(agent_index, int):
        return torch.full((batch,), agent_index, dtype=torch.long, device=device)
    idx = torch.as_tensor(agent_index, device=device).long().reshape(-1)
    if idx.numel() == 1 and batch != 1:
        idx = idx.expand(batch)
    if idx.shape != (batch,):
        raise ValueError(
            f"agent_index must be an int or of shape [{batch}], got {tuple(idx.shape)}"
        )
    return idx


def mirror_y(scenario: Scenario) -> Scenario:
    """The scenario mirrored about its x axis (y -> -y, yaw -> -yaw); a train-time augmentation.

    Left and right neighbour lanes swap, and so do each lane point's left and right extents.
    Region boxes mirror their y and yaw.
    """
    flip = torch.tensor([1.0, -1.0], dtype=scenario.dtype, device=scenario.device)
    box = scenario.region_box.clone()
    box[..., 1] = -box[..., 1]
    box[..., 2] = -box[..., 2]
    return scenario.replace(
        agent_xy=scenario.agent_xy * flip,
        agent_yaw=-scenario.agent_yaw,
        lane_xy=scenario.lane_xy * flip,
        lane_left=scenario.lane_right,
        lane_right=scenario.lane_left,
        lane_half_width=scenario.lane_half_width.flip(-1),
        region_box=box,
    )


# ----------------------------------------------------------------------------- extraction
def extract(
    scenario: Scenario, agent_index: int | torch.Tensor, cfg: FeatureConfig = FeatureConfig()
) -> AgentFeatures:
    """Features of agent ``agent_index`` (int or LongTensor[B]) of every scenario of the batch.

    The target should be valid at ``t_now`` (its pose there defines the frame); if it is not, the
    pose stored at t_now (usually zeros) is used and the result is meaningless but finite.
    """
    sc = scenario
    B, N, T = sc.agent_valid.shape
    dev, dtype = sc.device, sc.dtype
    ai = as_agent_index(agent_index, B, dev)
    ar = torch.arange(B, device=dev)
    t0 = sc.t_now
    Th, H = cfg.history_steps + 1, cfg.horizon

    p0 = sc.agent_xy[ar, ai, t0]  # [B, 2]
    psi0 = sc.agent_yaw[ar, ai, t0]  # [B]
    c, s = torch.cos(psi0), torch.sin(psi0)

    # -- history window of every agent, in the target frame (a slice, padded where it starts
    #    before the scenario's first step)
    hsteps = torch.arange(t0 - cfg.history_steps, t0 + 1, device=dev)
    lo = max(0, t0 - cfg.history_steps)
    n_pad = Th - (t0 + 1 - lo)
    a_xy = sc.agent_xy[:, :, lo : t0 + 1]  # [B, N, Th', 2]
    a_yaw = sc.agent_yaw[:, :, lo : t0 + 1]
    a_v = sc.agent_speed[:, :, lo : t0 + 1]
    a_valid = sc.agent_valid[:, :, lo : t0 + 1]
    if n_pad:
        a_xy = torch.cat([a_xy.new_zeros(B, N, n_pad, 2), a_xy], 2)
        a_yaw = torch.cat([a_yaw.new_zeros(B, N, n_pad), a_yaw], 2)
        a_v = torch.cat([a_v.new_zeros(B, N, n_pad), a_v], 2)
        a_valid = torch.cat([a_valid.new_zeros(B, N, n_pad), a_valid], 2)
    a_xy = rotate(a_xy - p0[:, None, None], c[:, None, None], s[:, None, None])
    a_dyaw = a_yaw - psi0[:, None, None]

    # -- target history
    t_xy, t_dyaw = a_xy[ar, ai], a_dyaw[ar, ai]  # [B, Th, 2], [B, Th]
    t_v, t_valid = a_v[ar, ai], a_valid[ar, ai]
    hist = (
        torch.cat(
            [
                t_xy / POS_SCALE,
                torch.cos(t_dyaw)[..., None],
                torch.sin(t_dyaw)[..., None],
                (t_v / SPEED_SCALE)[..., None],
                t_valid[..., None].to(dtype),
            ],
            -1,
        )
        * t_valid[..., None]
    )
    size = sc.agent_size[ar, ai] / torch.tensor(
        [LENGTH_SCALE, WIDTH_SCALE], dtype=dtype, device=dev
    )
    last_ok = t_valid[:, -1] & t_valid[:, -2] if Th >= 2 else t_valid[:, -1] & False
    last_disp = (t_xy[:, -1] - t_xy[:, -2]) * last_ok[:, None]

    # -- other agents: nearest over the history
    dist = (a_xy * a_xy).sum(-1)  # squared distances [B, N, Th]
    dist = torch.where(a_valid, dist, torch.full_like(dist, math.inf)).amin(-1)  # [B, N]
    dist[ar, ai] = math.inf
    dist = torch.where(dist <= cfg.agent_radius**2, dist, torch.full_like(dist, math.inf))
    sub = torch.arange(Th - 1, -1, -cfg.agent_stride, device=dev).flip(0)  # history rows kept
    Ta = sub.numel()
    ka = min(cfg.max_agents, N)
    key, order = torch.topk(dist, ka, dim=1, largest=False, sorted=True)  # [B, ka]
    present = torch.isfinite(key)
    o_xy = a_xy.gather(1, order[:, :, None, None].expand(-1, -1, Th, 2))[:, :, sub]
    o_dyaw = a_dyaw.gather(1, order[:, :, None].expand(-1, -1, Th))[:, :, sub]
    o_v = a_v.gather(1, order[:, :, None].expand(-1, -1, Th))[:, :, sub]
    o_valid = a_valid.gather(1, order[:, :, None].expand(-1, -1, Th))[:, :, sub]
    o_valid = o_valid & present[..., None]
    o_size = sc.agent_size.gather(1, order[..., None].expand(-1, -1, 2))  # [B, ka, 2]
    rel_t = (hsteps[sub] - t0).to(dtype) / max(1, cfg.history_steps)  # [Ta]
    agents = (
        torch.cat(
            [
                o_xy / POS_SCALE,
                torch.cos(o_dyaw)[..., None],
                torch.sin(o_dyaw)[..., None],
                (o_v / SPEED_SCALE)[..., None],
                (o_size[..., 0] / LENGTH_SCALE)[:, :, None, None].expand(-1, -1, Ta, 1),
                (o_size[..., 1] / WIDTH_SCALE)[:, :, None, None].expand(-1, -1, Ta, 1),
                rel_t[None, None, :, None].expand(B, ka, Ta, 1),
                o_valid[..., None].to(dtype),
            ],
            -1,
        )
        * o_valid[..., None]
    )
    if ka < cfg.max_agents:  # pad to a fixed token count
        pad = cfg.max_agents - ka
        agents = torch.cat([agents, agents.new_zeros(B, pad, Ta, AGENT_DIM)], 1)
        o_valid = torch.cat([o_valid, o_valid.new_zeros(B, pad, Ta)], 1)

    lanes, l_valid = _lane_tokens(sc, p0, c, s, cfg)

    # -- future
    fsteps = torch.arange(t0 + 1, t0 + 1 + H, device=dev)
    f_in = fsteps < T
    fidx = fsteps.clamp(max=T - 1)
    f_xy = sc.agent_xy[ar, ai][:, fidx]  # [B, H, 2]
    f_valid = sc.agent_valid[ar, ai][:, fidx] & f_in
    f_xy = rotate(f_xy - p0[:, None], c[:, None], s[:, None]) * f_valid[..., None]
    now_ok = sc.agent_valid[ar, ai, t0]
    prev_xy = torch.cat([torch.zeros_like(f_xy[:, :1]), f_xy[:, :-1]], 1)
    prev_ok = torch.cat([now_ok[:, None], f_valid[:, :-1]], 1)
    d_valid = f_valid & prev_ok
    disp = (f_xy - prev_xy) * d_valid[..., None]

    return AgentFeatures(
        hist=hist,
        hist_valid=t_valid,
        size=size,
        agents=agents,
        agents_valid=o_valid,
        lanes=lanes,
        lanes_valid=l_valid,
        future=f_xy,
        future_valid=f_valid,
        disp=disp,
        disp_valid=d_valid,
        last_disp=last_disp,
        origin=torch.cat([p0, psi0[:, None]], -1),
        dt=float(sc.dt),
    )


def _lane_tokens(
    sc: Scenario, p0: torch.Tensor, c: torch.Tensor, s: torch.Tensor, cfg: FeatureConfig
) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``max_lanes`` closest lanes, resampled around the target. -> [B, Kl, M, 6], [B, Kl, M].

    Distance of the origin p_0 to segment [a, b] with u = b - a:
    t = clamp((p_0 - a) . u / |u|^2, 0, 1), d = |a + t u - p_0|; a lane's distance is the minimum
    over its real segments, and the projection's arc length s_p = s_0(seg) + t |u| on the closest
    one. Padded segments are skipped altogether (most of a batch's [L, P] grid is padding), so
    the geometry costs O(real segments), not O(B L P).
    """
    B, L, P, _ = sc.lane_xy.shape
    dev, dtype = sc.device, sc.dtype
    M = cfg.lane_points
    kl = min(cfg.max_lanes, L)
    # valid points are a prefix of each row; a uint8 view of the bools avoids a cast copy
    n_pts = sc.lane_valid.view(torch.uint8).sum(-1, dtype=torch.int32).long()  # [B, L]
    nseg = (n_pts - 1).clamp(min=0)
    if P < 2 or not bool((nseg > 0).any()):
        z = torch.zeros(B, cfg.max_lanes, M, LANE_DIM, dtype=dtype, device=dev)
        return z, torch.zeros(B, cfg.max_lanes, M, dtype=torch.bool, device=dev)
    # compact list of the real segments, ordered by (scenario, lane, segment)
    counts = nseg.reshape(-1)  # [B L]
    first = torch.cumsum(counts, 0) - counts  # position of each lane's first segment
    K = int(counts.sum())
    lane_id = torch.repeat_interleave(torch.arange(B * L, device=dev), counts)  # [K]
    q_id = torch.arange(K, device=dev) - first.index_select(0, lane_id)
    b_id = lane_id // L
    pt = lane_id * P + q_id  # flat index of the segment's start point
    pts = sc.lane_xy.reshape(-1, 2)
    start, end = pts.index_select(0, pt), pts.index_select(0, pt + 1)
    ax, ay = (start - p0.index_select(0, b_id)).unbind(-1)
    ux, uy = (end - start).unbind(-1)
    len2 = ux * ux + uy * uy
    t = (-(ax * ux + ay * uy) / len2.clamp(min=1e-12)).clamp(0.0, 1.0)
    dx, dy = ax + t * ux, ay + t * uy
    d2 = dx * dx + dy * dy
    seg_len = len2.sqrt()
    # arc length at each segment's end, per lane: global cumsum minus the lane's start offset
    csum = torch.cumsum(seg_len.double(), 0)
    base = (csum - seg_len).index_select(0, first.clamp(max=max(K - 1, 0)))  # [B L]
    s_end = csum - base.index_select(0, lane_id)  # [K] float64
    s_start = s_end - seg_len
    inf = torch.full((B * L,), math.inf, dtype=dtype, device=dev)
    lane_d2 = inf.scatter_reduce(0, lane_id, d2, "amin")
    pos = torch.arange(K, device=dev)
    is_best = d2 <= lane_d2.index_select(0, lane_id)
    big = torch.full((B * L,), K, dtype=torch.long, device=dev)
    best = big.scatter_reduce(0, lane_id, torch.where(is_best, pos, K), "amin").clamp(max=K - 1)
    s_proj = (s_start.index_select(0, best) + (t * seg_len).double().index_select(0, best)).view(
        B, L
    )

    key, order = torch.topk(lane_d2.view(B, L), kl, dim=1, largest=False, sorted=True)  # [B, kl]
    lane_ok = torch.isfinite(key)
    gl = order + torch.arange(B, device=dev)[:, None] * L  # global lane ids [B, kl]
    total = (s_end.index_select(0, (first + counts - 1).clamp(0, K - 1)) * (counts > 0)).view(B, L)
    total = total.gather(1, order)
    offs = torch.linspace(-cfg.lane_back, cfg.lane_ahead, M, dtype=torch.float64, device=dev)
    q = s_proj.gather(1, order)[..., None] + offs  # [B, kl, M]
    p_ok = (q >= -1e-3) & (q <= total[..., None] + 1e-3) & lane_ok[..., None]
    qc = torch.minimum(q.clamp(min=0.0), total[..., None])
    # one search over all lanes: key = lane id * span + s is increasing along the compact list
    span = float(s_end.max()) + 1.0 if K else 1.0
    seg_key = lane_id.double() * span + s_end
    j = torch.searchsorted(seg_key, (gl.double()[..., None] * span + qc).reshape(-1))
    j = j.view(B, kl, M)
    lo = first.index_select(0, gl.reshape(-1)).view(B, kl, 1)
    hi = lo + counts.index_select(0, gl.reshape(-1)).view(B, kl, 1) - 1
    j = torch.minimum(torch.maximum(j, lo), hi.clamp(min=0)).clamp(0, K - 1)
    a_q = start[j]  # [B, kl, M, 2]
    u_q = end[j] - a_q
    l_q = seg_len[j]
    frac = ((qc - s_start[j]).to(dtype) / l_q.clamp(min=1e-6)).clamp(0.0, 1.0)
    xy = rotate(a_q + frac[..., None] * u_q - p0[:, None, None], c[:, None, None], s[:, None, None])
    tang = rotate(u_q / l_q.clamp(min=1e-6)[..., None], c[:, None, None], s[:, None, None])
    width = sc.lane_width.gather(1, order)[..., None].expand(-1, -1, M)
    lanes = (
        torch.cat(
            [
                xy / POS_SCALE,
                tang,
                (width / WIDTH_SCALE)[..., None] / 2.0,
                p_ok[..., None].to(dtype),
            ],
            -1,
        )
        * p_ok[..., None]
    )
    if kl < cfg.max_lanes:
        pad = cfg.max_lanes - kl
        lanes = torch.cat([lanes, lanes.new_zeros(B, pad, M, LANE_DIM)], 1)
        p_ok = torch.cat([p_ok, p_ok.new_zeros(B, pad, M)], 1)
    return lanes, p_ok
