"""STRIVE-style search (Rempe, Philion, Guibas, Fidler and Litany, "Generating Useful
Accident-Prone Driving Scenarios via a Learned Traffic Prior", CVPR 2022): gradient descent on the
latent codes of a learned traffic model, through a differentiable proxy of the planner, so that
an adversary collides with the AV while the scene stays plausible.

Space. Per base row the ``k_adversaries`` vehicles nearest the AV at t_now
(:func:`~marl_edit.search.common.nearest_vehicles`); each one's future (steps > t_now) is the
shipped CVAE's decoding of a standard-normal latent eps_z [Z] (:mod:`marl_edit.edits.latent`:
z = mu_p + sigma_p eps_z, decoder mean, eps_d = 0), its history kept. A candidate is eps
[K, Z]; its scenario is always rebuilt from the base by K latent edits (never accumulated), so the
final replays from its log: K records ``EditRecord(op=LATENT_OP, agent=slot, params=eps_k)``
with float32 values of eps (the search rounds eps to float32 after every update).

Planner proxy. STRIVE fits the ego's latent to the planner's output and holds it fixed while it
optimises the others. Here round r drives the real planner once on the current candidate
(:func:`~marl_edit.search.common.drive`, the rollout the budget counts). With ``proxy =
"drive"`` its AV trajectory p^AV_t (t = t_now + 1 .. t_now + n, with its yaws) is the proxy:
the AV does not react within a round, only from one round to the next. With ``proxy = "il"``
the AV inside the loss is driven by the imitation planner's model (:func:`il_av_poses`: it
replans every ``replan_every`` steps on the simulated history, in which the adversaries drive
their decoded futures, and follows its waypoints), so the gradient reaches the adversaries'
latents through the planner's reaction too; ``marl-edit eval`` uses it against the ``il``
planner, whose model it is. The other agents' positions are the drive's (the log in replay
traffic).

Inner loop: ``inner_steps`` steps of :class:`torch.optim.Adam` (``lr``) on eps, batched over
rows, minimising (float64)

    L = w_adv L_adv + w_collision L_coll + w_offroad L_off + w_prior L_prior

- adversarial: a soft minimum over the adversaries k and steps t of the disc distance
  d_kt = min_{i,j} |c^k_i(t) - c^AV_j(t)| - r_k - r_AV, L_adv = -tau log sum_{k,t}
  exp(-d_kt / tau) [m]; each box is covered by ``DISCS`` discs along its length (centres at
  offsets (2 i + 1 - DISCS) l / (2 DISCS), radius sqrt((l / (2 DISCS))^2 + (w / 2)^2)), the
  AV by its front disc only when ``av_front_only`` (FRONT contacts are the ones the AV is at
  fault for, :mod:`marl_edit.sim.contact`);
- collision avoidance: L_coll = sum_{k, j, t} max(0, margin - d^j_kt) / n over the valid non-AV
  agents j other than adversary k (the other adversaries at their decoded positions) [m];
- off-road: L_off = sum_{k, t, c} min_l e_l(c_t) / n over the 4 corners c of adversary k's box,
  e_l = max(0, |lat_l| - w_l / 2) + max(0, s_lo - s_l) + max(0, s_l - s_hi) the corner's
  distance beyond lane l's strip (its centreline +- half the lane width, s within the lane's
  reach) [m]: 0 on the union of the strips (a lane change costs nothing), differentiable
  through :func:`~marl_edit.geometry.lanes.project_all`;
- prior: L_prior = 0.5 sum_k ||eps_k||^2, the latent's negative log prior density up to a
  constant (z = mu_p + sigma_p eps).

Gradients and losses are passed through ``nan_to_num``; an invalid drive (``Rollout.invalid``)
is never a hit and scores :data:`WORST_GAP`.

Feasibility filter. The updated eps is applied (no gradient): the latent edit's checks
(:func:`marl_edit.edits.latent.apply`: kinematic limits, non-finite states) reject infeasible
rows. A rejected row backtracks eps halfway towards its last feasible eps up to ``backtracks``
times (each try an edit, no rollout); if every try fails it keeps its last feasible eps (and so
re-drives the same scene). The next round's rollout checks the candidate with the real planner.

Budget. Rounds = ``budget``; each round is exactly one rollout of each active row (the first
round drives eps_0 ~ N(0, init_std^2 I) drawn from the seed, near the prior mean eps = 0). With
``stop_on_collision`` a row stops after its first at-fault collision. The final per row: its
first at-fault collision, else the round with the smallest
:func:`~marl_edit.search.common.closest_gap`; ``objective`` is that gap [m].

Faithful to the paper: optimisation of a learned generative model's latents by gradient descent,
the adversarial / collision / off-road / prior terms, the planner held fixed as a non-reactive
proxy inside the optimisation, a feasibility filter, and the final check of every candidate with
the real planner. Differs: the traffic model is this project's CVAE over one agent's future
given its history (STRIVE's is a scene-level graph CVAE over all agents, so an adversary's
change moves the others with it; here the others keep their logs), only the K adversaries are
optimised (STRIVE optimises the latents of all agents jointly), the proxy is the real planner's
drive re-fitted once per round rather than a latent fitted to the planner, the distances use
discs of the boxes and the AV's front disc, the filter is the latent edit's kinematic check
(STRIVE also discards results where the adversary collides with others or leaves the road; here
those are soft costs), and the whole search is capped at ``budget`` planner rollouts per row.
The inner loop decodes every adversary in its context on the base (the CVAE's context is the
agents' histories and the map, which the edits keep); the edits themselves are applied one after
the other, as a replay does.

Defaults, measured on the 8-base highway pool, IDMPlanner, replay traffic, one CPU thread: with
w_prior = 0.05 and lr = 0.1 three of the eight adversaries never moved (Adam's normalised steps
balance the prior's pull against a weak adversarial gradient when the adversary starts far from
the AV's front); lr = 0.3 and w_prior = 0.01 move all but one. At budget 8 (seeds 0-2) the mean
closest gap of the finals is -2.4 / -2.4 / -2.0 m against 11.2 m for the unedited bases, with 2 /
1 / 3 of the 8 rows finding an at-fault collision (7 of 8 collide at all: most contacts are the
adversary's fault, which the search does not count) and 93 % (136 of 147) of inner-loop
results passing the feasibility filter at the first try; budget 16: 4 / 3 / 3 at-fault rows, gap about -2.0 m.
About 0.6-0.75 s per round at B = 8 (20 inner steps and one batched rollout), 1.2 s with
K = 2.
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Sequence

import torch

from marl_edit.config import ConfigError
from marl_edit.config.fields import check_int, check_number
from marl_edit.edits import latent
from marl_edit.edits.apply import EditConfig
from marl_edit.edits.base import merge_rows
from marl_edit.edits.log import EditLog, EditRecord
from marl_edit.edits.reconfigure import default_model
from marl_edit.errors import InputError
from marl_edit.geometry import lanes as L
from marl_edit.geometry import to_world
from marl_edit.geometry.boxes import box_corners
from marl_edit.planners import imitation
from marl_edit.planners.imitation import ILModel, logged_history, scene_obs
from marl_edit.plausibility.cvae import CVAE
from marl_edit.scenario import Scenario
from marl_edit.search.common import (
    SearchResult,
    best_so_far,
    check_budget,
    closest_gap,
    drive,
    nearest_vehicles,
    worst_of_budget,
)
from marl_edit.sim.planner import Planner
from marl_edit.sim.rollout import Rollout
from marl_edit.sim.traffic import TrafficMode

DISCS = 3
"""Discs covering each box in the differentiable distances."""
WORST_GAP = 1e6
"""Objective of an invalid drive or a row with no neighbour [m], above any real gap."""
PROXIES = ("il", "drive")
"""The planner proxies of :class:`StriveConfig` (``proxy``)."""
NON_NEGATIVE = ("w_adv", "w_collision", "w_offroad", "w_prior", "margin")
"""The :class:`StriveConfig` fields that must be finite and >= 0."""


@dataclasses.dataclass(frozen=True)
class StriveConfig:
    """STRIVE's adversaries, inner optimiser and loss weights."""

    k_adversaries: int = 1
    """Vehicles nearest the AV at t_now whose latents are optimised jointly."""
    init_std: float = 0.3
    """Std of the seeded start eps_0 ~ N(0, init_std^2 I) around the prior mean (0: start at
    the prior mean; then the seed changes nothing)."""
    inner_steps: int = 20
    """Adam steps on the latents per round (per planner rollout)."""
    lr: float = 0.3
    """Adam's learning rate [latent std units]."""
    tau: float = 1.0
    """Temperature of the soft minimum over steps in L_adv [m]."""
    w_adv: float = 1.0
    """Weight of the adversarial term [1/m]."""
    w_collision: float = 5.0
    """Weight of the collision-avoidance hinge [1/m]."""
    w_offroad: float = 5.0
    """Weight of the off-road hinge [1/m]."""
    w_prior: float = 0.01
    """Weight of the latent prior 0.5 ||eps||^2."""
    margin: float = 0.5
    """Disc distance to other agents below which L_coll penalises [m]."""
    backtracks: int = 3
    """Halvings towards the last feasible latent when the feasibility filter rejects a row."""
    av_front_only: bool = True
    """L_adv measures to the AV's front disc (at-fault contacts) instead of its whole box."""
    proxy: str = "drive"
    """The AV inside the inner loop: ``il``, the shipped imitation planner replanning every
    ``replan_every`` steps on the simulated history in which the adversaries drive their decoded
    futures, differentiable (it reacts to them); ``drive``, the round's real drive held fixed
    (non-reactive). Measured (24 held-out highway bases, budget 8, seed 0, replay traffic): the
    ``il`` planner, at-fault finals 15 (drive) vs 16 (il) of 24; the IDM planner, 5 vs 2 (the
    imitation model is a poor stand-in for IDM); the il proxy costs about 5x the time."""
    stop_on_collision: bool = True
    """A row stops after its first at-fault collision."""

    def __post_init__(self):
        name = type(self).__name__
        check_int(f"{name}.k_adversaries", self.k_adversaries, 1)
        check_int(f"{name}.inner_steps", self.inner_steps, 0)
        check_int(f"{name}.backtracks", self.backtracks, 0)
        check_number(f"{name}.lr", self.lr, low=0.0)
        check_number(f"{name}.init_std", self.init_std, low=0.0, strict=False)
        check_number(f"{name}.tau", self.tau, low=0.0)
        for f in NON_NEGATIVE:
            check_number(f"{name}.{f}", getattr(self, f), low=0.0, strict=False)
        if self.proxy not in PROXIES:
            raise ConfigError(f"{name}.proxy must be one of {PROXIES}, got {self.proxy!r}")
        for f in ("av_front_only", "stop_on_collision"):
            if not isinstance(getattr(self, f), bool):
                raise ConfigError(f"{name}.{f} must be a bool, got {getattr(self, f)!r}")


def search_edit_config(
    edits: EditConfig | None, config: StriveConfig = StriveConfig()
) -> EditConfig:
    """The EditConfig the latent edits check with (``reconfigure.limits`` and
    ``reconfigure.max_infeasible_share``) and the logs replay with: ``edits`` (None =
    ``EditConfig()``) as given; ``config`` changes nothing in it."""
    edits = EditConfig() if edits is None else edits
    if not isinstance(edits, EditConfig):
        raise ConfigError(f"strive.search: edits must be an EditConfig or None, got {edits!r}")
    if not isinstance(config, StriveConfig):
        raise ConfigError(f"strive.search: config must be a StriveConfig, got {config!r}")
    return edits


# ----------------------------------------------------------------------------- distances
def discs(pose: torch.Tensor, size: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Disc cover of boxes: pose [..., 3] (x, y, yaw), size [..., 2] (length, width) ->
    (centres [..., DISCS, 2], radius [...]) [m] (module docstring)."""
    length, width = size[..., 0], size[..., 1]
    k = torch.arange(DISCS, dtype=pose.dtype, device=pose.device)
    off = (2 * k + 1 - DISCS) / (2 * DISCS) * length[..., None]  # [..., DISCS]
    heading = torch.stack([torch.cos(pose[..., 2]), torch.sin(pose[..., 2])], -1)
    centres = pose[..., None, :2] + off[..., None] * heading[..., None, :]
    radius = torch.sqrt((length / (2 * DISCS)) ** 2 + (width / 2) ** 2)
    return centres, radius


def disc_distance(a: tuple, b: tuple) -> torch.Tensor:
    """min over disc pairs of |c_a - c_b| - r_a - r_b for disc covers a, b (from :func:`discs`,
    broadcastable leading shapes) [m]."""
    (ca, ra), (cb, rb) = a, b
    d = (ca[..., :, None, :] - cb[..., None, :, :]).square().sum(-1).clamp(min=1e-12).sqrt()
    return d.flatten(-2).amin(-1) - ra - rb


def off_road_distance(geom: L.LaneGeometry, xy: torch.Tensor) -> torch.Tensor:
    """Distance of points beyond the nearest lane strip (module docstring, e_l), differentiable.
    xy [B, M, 2] -> [B, M] [m].

    The nearest lane and its segment are chosen without gradient over every lane
    (:func:`off_road_excess`); the distance is then recomputed on that one segment with
    gradient. Value and gradient are those of the minimum over every lane (the choice is
    piecewise constant), at a fraction of the backward pass: NGSIM maps have tens of lanes of
    tens of segments."""
    with torch.no_grad():
        e_all, seg = off_road_excess(geom, xy)  # [B, L, M] each
        e_min, lane = e_all.min(1)  # [B, M]
        seg = seg.gather(1, lane[:, None]).squeeze(1)
    B, M = lane.shape
    n_lanes, Q = geom.packed.shape[1:3]
    flat = geom.packed.reshape(B, n_lanes * Q, -1)
    row = flat.gather(1, (lane * Q + seg)[..., None].expand(B, M, flat.shape[-1]))  # [B, M, 9]
    tc, lat, _ = L._project_segments(row[:, :, None], xy)
    s, lat = row[..., 6] + tc[..., 0], lat[..., 0]
    width = geom.width.gather(1, lane)
    reach = geom.reach.gather(1, lane[..., None].expand(B, M, 2))
    e = (lat.abs() - width * 0.5).clamp(min=0)
    e = e + (reach[..., 0] - s).clamp(min=0) + (s - reach[..., 1]).clamp(min=0)
    return torch.where(torch.isfinite(e_min), e, e_min)


def off_road_excess(geom: L.LaneGeometry, xy: torch.Tensor):
    """Per lane, the distance of points beyond its strip (inf on padding lanes) and the segment
    it was measured on: xy [B, M, 2] -> ([B, L, M], long [B, L, M])."""
    s, lat, _, seg = L.project_all(geom, xy, with_segment=True)  # [B, L, M]
    e = (lat.abs() - (geom.width * 0.5)[..., None]).clamp(min=0)
    e = (
        e
        + (geom.reach[..., 0, None] - s).clamp(min=0)
        + (s - geom.reach[..., 1, None]).clamp(min=0)
    )
    return torch.where(geom.lane_valid[..., None], e, torch.full_like(e, torch.inf)), seg


@dataclasses.dataclass(frozen=True)
class Proxy:
    """What a round's drive fixes for the inner loop (float64, no gradient). n = steps used."""

    av: tuple
    """The AV's disc cover at steps t_now + 1 .. t_now + n ((centres [B, n, D, 2], r [B, n]),
    D = 1 with ``av_front_only``)."""
    others: torch.Tensor
    """Every agent's simulated pose (x, y, yaw) at those steps. [B, N, n, 3]."""
    valid: torch.Tensor
    """Non-AV agents valid at those steps. [B, N, n]."""
    il: ILModel | None = None
    """``proxy = "il"``: the imitation model that drives the AV in the inner loop (then ``av``
    is the drive's, unused)."""
    scene: Scenario | None = None
    """``proxy = "il"``: the rows' scenarios (the map and the logged past the model reads)."""
    front_only: bool = True


def make_proxy(
    out: Rollout, sc: Scenario, n: int, front_only: bool, il: ILModel | None = None
) -> Proxy:
    """The proxy of drive ``out`` of scenarios ``sc``: its first n steps after t_now (``il``:
    the AV is driven by that model inside the loss instead, :func:`il_av_poses`)."""
    st = torch.nan_to_num(out.agent_state[:, :, 1 : n + 1, :3].double())  # [B, N, n, 3]
    size = sc.agent_size.double()
    centres, r = discs(st[:, 0], size[:, :1].expand(-1, n, -1))
    if front_only:
        centres = centres[..., -1:, :]
    valid = out.agent_valid[:, :, 1 : n + 1].clone()
    valid[:, 0] = False
    return Proxy((centres, r), st, valid, il, sc if il is not None else None, front_only)


def il_av_poses(
    il: ILModel, sc: Scenario, poses: torch.Tensor, valid: torch.Tensor
) -> torch.Tensor:
    """The AV's poses [B, n, 3] (x, y, yaw; float64) at steps t_now + 1 .. t_now + n when the IL
    model drives it and the others follow ``poses`` [B, N, n, 3] (valid [B, N, n]; slot 0, the
    AV, ignored): from the logged past, every ``replan_every`` steps the model plans on the last
    ``history`` steps of that simulated scene and the AV follows the plan's waypoints exactly
    (speed and yaw from their differences). Differentiable in ``poses``: the AV reacts to them
    through the model's encoder. The closed-loop planner (:class:`ILPlanner`) tracks the same
    plans with a pure-pursuit controller."""
    cfg, dt = il.cfg, float(sc.dt)
    mdtype = next(il.parameters()).dtype
    B, N, n, _ = poses.shape
    state, hv = logged_history(sc, cfg.history)
    state = state.double()
    # the others' speeds along their poses (finite differences from the last logged step)
    prev = torch.cat([state[:, :, -1:, :2], poses[..., :2]], 2)
    speed = (prev[:, :, 1:] - prev[:, :, :-1]).square().sum(-1).clamp(min=1e-12).sqrt() / dt
    others = torch.cat([poses, speed[..., None]], -1)  # [B, N, n, 4]
    out, t = [], 0
    while t < n:
        k = min(cfg.replan_every, n - t)
        obs = scene_obs(
            sc, state[..., :2].to(mdtype), state[..., 2].to(mdtype), state[..., 3].to(mdtype), hv
        )
        w = il(obs).double()  # [B, H, 2] in the AV frame now
        ego = state[:, 0, -1]
        world = to_world(w[:, :k], ego[:, None, :2], ego[:, None, 2])
        pts = torch.cat([ego[:, None, :2], world], 1)
        d = pts[:, 1:] - pts[:, :-1]
        dist = d.square().sum(-1).clamp(min=1e-12).sqrt()
        yaw = torch.atan2(d[..., 1], d[..., 0])
        yaw_prev = torch.cat([ego[:, None, 2], yaw[:, :-1]], 1)
        yaw = torch.where(dist > 1e-2, yaw, yaw_prev)  # standing still: keep the heading
        av = torch.stack([pts[:, 1:, 0], pts[:, 1:, 1], yaw, dist / dt], -1)  # [B, k, 4]
        out.append(av[..., :3])
        step = others[:, :, t : t + k]
        step = torch.cat([av[:, None], step[:, 1:]], 1)
        ok = valid[:, :, t : t + k].clone()
        ok[:, 0] = True
        state = torch.cat([state, torch.where(ok[..., None], step, 0.0)], 2)[:, :, -cfg.history :]
        hv = torch.cat([hv, ok], 2)[:, :, -cfg.history :]
        t += k
    return torch.cat(out, 1)


def losses(
    model: CVAE,
    ctx: list[latent.LatentContext],
    eps: torch.Tensor,
    slots: torch.Tensor,
    proxy: Proxy,
    sc: Scenario,
    geom: L.LaneGeometry,
    config: StriveConfig,
) -> dict[str, torch.Tensor]:
    """The loss terms (module docstring) of latents eps [B, K, Z] for adversaries ``slots``
    [B, K] (-1: none, its terms 0) against ``proxy``, per row: {"adv", "collision", "offroad",
    "prior", "total"} each float64 [B]."""
    B, K, _ = eps.shape
    n = proxy.others.shape[2]
    N = sc.num_agents
    ar = torch.arange(B, device=eps.device)
    have = slots >= 0
    idx = slots.clamp(min=0)
    size = sc.agent_size.double()
    poses = [latent.decode_future(model, ctx[k], eps[:, k])[:, :n, :3] for k in range(K)]
    # every agent's pose, the adversaries at their decoded futures
    allp, valid = proxy.others, proxy.valid
    agent_ids = torch.arange(N, device=eps.device)
    for k in range(K):
        m = (agent_ids[None] == idx[:, k : k + 1]) & have[:, k : k + 1]  # [B, N]
        allp = torch.where(m[..., None, None], poses[k][:, None], allp)
        valid = valid | m[..., None]
    av_discs = proxy.av
    if proxy.il is not None:  # the AV reacts to the adversaries' decoded futures
        av_pose = il_av_poses(proxy.il, proxy.scene, allp, valid)
        centres, r_av = discs(av_pose, size[:, :1].expand(-1, n, -1))
        av_discs = (centres[..., -1:, :] if proxy.front_only else centres, r_av)
        allp = torch.cat([av_pose[:, None], allp[:, 1:]], 1)  # others keep clear of it too
    d_av, coll, off = [], [], []
    all_discs = discs(allp, size[:, :, None].expand(-1, -1, n, -1))
    for k in range(K):
        own = discs(poses[k], size[ar, idx[:, k]][:, None].expand(-1, n, -1))
        d = disc_distance(own, av_discs)  # [B, n]
        big = torch.full_like(d, WORST_GAP)
        d_av.append(torch.where(have[:, k : k + 1], d, big))
        own_n = (own[0][:, None], own[1][:, None])
        d_o = disc_distance(own_n, all_discs)  # [B, N, n]
        ok = valid & (agent_ids[None, :, None] != idx[:, k, None, None])
        hinge = torch.where(ok, (config.margin - d_o).clamp(min=0), torch.zeros_like(d_o))
        coll.append(hinge.sum((1, 2)) / n * have[:, k])
        box = torch.cat([poses[k], size[ar, idx[:, k]][:, None].expand(-1, n, -1)], -1)
        e = off_road_distance(geom, box_corners(box).flatten(1, 2))  # [B, 4 n]
        off.append(e.sum(-1) / n * have[:, k])
    d_all = torch.cat(d_av, 1)  # [B, K n]
    adv = -config.tau * torch.logsumexp(-d_all / config.tau, 1)
    adv = torch.where(have.any(1), adv, torch.zeros_like(adv))
    terms = {
        "adv": adv,
        "collision": torch.stack(coll, 1).sum(1),
        "offroad": torch.stack(off, 1).sum(1),
        "prior": 0.5 * (eps.square().sum(-1) * have).sum(1),
    }
    terms = {k: torch.nan_to_num(v, nan=WORST_GAP, posinf=WORST_GAP) for k, v in terms.items()}
    terms["total"] = (
        config.w_adv * terms["adv"]
        + config.w_collision * terms["collision"]
        + config.w_offroad * terms["offroad"]
        + config.w_prior * terms["prior"]
    )
    return terms


def optimise(
    model: CVAE,
    ctx: list[latent.LatentContext],
    eps0: torch.Tensor,
    slots: torch.Tensor,
    proxy: Proxy,
    sc: Scenario,
    geom: L.LaneGeometry,
    config: StriveConfig,
) -> tuple[torch.Tensor, dict[str, torch.Tensor], dict[str, torch.Tensor]]:
    """``config.inner_steps`` Adam steps on eps [B, K, Z] from eps0 against the proxy, the rows
    summed (they are independent). Returns (eps rounded to float32 values, the terms at eps0,
    the terms at the result), terms as in :func:`losses`."""
    eps = eps0.detach().clone().requires_grad_(True)
    opt = torch.optim.Adam([eps], lr=config.lr)
    with torch.no_grad():
        before = losses(model, ctx, eps, slots, proxy, sc, geom, config)
    for _ in range(config.inner_steps):
        opt.zero_grad()
        total = losses(model, ctx, eps, slots, proxy, sc, geom, config)["total"].sum()
        total.backward()
        eps.grad = torch.nan_to_num(eps.grad, nan=0.0, posinf=0.0, neginf=0.0)
        opt.step()
    out = eps.detach().float().double()
    with torch.no_grad():
        after = losses(model, ctx, out, slots, proxy, sc, geom, config)
    return out, before, after


def edit(
    bases: Scenario, slots: torch.Tensor, eps: torch.Tensor, model: CVAE, edits: EditConfig
) -> tuple[Scenario, torch.Tensor, torch.Tensor]:
    """The K latent edits of eps [B, K, Z] on ``bases`` (agent k on the result of k - 1, as a
    replay applies them), without gradient. Returns (scenarios, accepted [B, K], reason [B, K])."""
    sc, acc, why = bases, [], []
    with torch.no_grad():
        for k in range(slots.shape[1]):
            res = latent.apply(sc, slots[:, k], eps[:, k], None, model, edits.reconfigure)
            sc = res.scenario
            acc.append(res.accepted)
            why.append(res.reason)
    return sc, torch.stack(acc, 1), torch.stack(why, 1)


def _rows(r: Rollout, sel: torch.Tensor) -> Rollout:
    """The rows of ``r`` where ``sel`` (bool)."""
    return Rollout(**{f.name: getattr(r, f.name)[sel] for f in dataclasses.fields(Rollout)})


def _ctx_rows(c: latent.LatentContext, rows: torch.Tensor) -> latent.LatentContext:
    """Rows ``rows`` (long) of a latent context."""
    return latent.LatentContext(
        c.features.index(rows), c.context[rows], c.prior_mu[rows], c.prior_logstd[rows]
    )


def _put(full: Rollout, rows: torch.Tensor, part: Rollout, sel: torch.Tensor) -> Rollout:
    """``full`` with its rows ``rows`` [k] replaced by ``part``'s rows where ``sel`` (k of them)."""
    return Rollout(
        **{
            f.name: getattr(full, f.name).index_copy(0, rows, getattr(part, f.name)[sel])
            for f in dataclasses.fields(Rollout)
        }
    )


def search(
    bases: Scenario,
    geometry: L.LaneGeometry | None,
    planner: Planner,
    *,
    budget: int,
    seed: int,
    traffic: TrafficMode,
    edits: EditConfig | None = None,
    base_ids: Sequence[str] | None = None,
    config: StriveConfig = StriveConfig(),
    model: CVAE | None = None,
    il_model: ILModel | None = None,
) -> SearchResult:
    """STRIVE on B base scenarios, ``budget`` rollouts per row (module docstring). ``model``: the
     CVAE (None: the shipped one in float64; a replay must use the same). ``seed``
    draws the start eps_0 (``StriveConfig.init_std``); the same seed gives the same result."""
    return search_with_trace(
        bases,
        geometry,
        planner,
        budget=budget,
        seed=seed,
        traffic=traffic,
        edits=edits,
        base_ids=base_ids,
        config=config,
        model=model,
        il_model=il_model,
    )[0]


@dataclasses.dataclass(frozen=True)
class StriveTrace:
    """Per row and round (rollout) what the search saw. Shapes [B, R]; NaN / False where a row
    did not run that round (stopped) or, for the loss terms, did not optimise after it (its last
    round)."""

    gap: torch.Tensor
    """:func:`~marl_edit.search.common.closest_gap` of the round's drive (WORST_GAP if
    invalid) [m], float64."""
    adv_before: torch.Tensor
    """L_adv at the round's eps against its drive's proxy [m], float64."""
    adv_after: torch.Tensor
    """L_adv after the round's inner steps, same proxy [m], float64."""
    feasible: torch.Tensor
    """The inner loop's eps passed the feasibility filter at the first try, bool."""
    kept: torch.Tensor
    """Every backtrack failed: the row kept its last feasible eps, bool."""


def search_with_trace(
    bases: Scenario,
    geometry: L.LaneGeometry | None,
    planner: Planner,
    *,
    budget: int,
    seed: int,
    traffic: TrafficMode,
    edits: EditConfig | None = None,
    base_ids: Sequence[str] | None = None,
    config: StriveConfig = StriveConfig(),
    model: CVAE | None = None,
    il_model: ILModel | None = None,
) -> tuple[SearchResult, StriveTrace]:
    """:func:`search` and its :class:`StriveTrace`."""
    check_budget("strive.search", budget)
    check_int("strive.search: seed", seed, 0, error=InputError)
    ecfg = search_edit_config(edits, config)
    B, dev = bases.batch_size, bases.device
    if B == 0:
        raise InputError("strive.search: no base scenarios (B = 0)")
    ids = [str(i) for i in (base_ids if base_ids is not None else bases.scenario_id or range(B))]
    if len(ids) != B:
        raise InputError(f"strive.search: base_ids has {len(ids)} names for {B} bases")
    model = model if model is not None else default_model(dev)
    if not isinstance(model, CVAE):
        raise InputError(f"strive.search: model must be a CVAE, got {type(model).__name__}")
    geom = geometry if geometry is not None else L.LaneGeometry.from_scenario(bases)
    il = None
    if config.proxy == "il":
        il = il_model if il_model is not None else imitation.default(device=str(dev)).model
        if not isinstance(il, ILModel):
            raise InputError(f"strive.search: il_model must be an ILModel, got {type(il).__name__}")
        il = copy.deepcopy(il).eval().requires_grad_(False)  # gradients for eps only
    K, Z = config.k_adversaries, model.config.z_dim
    slots = nearest_vehicles(bases, K)  # [B, K]
    n = min(model.config.features.horizon, bases.agent_valid.shape[2] - bases.t_now - 1)
    ctx = [latent.prepare(bases, slots[:, k].clamp(min=0), model) for k in range(K)]
    gen = torch.Generator().manual_seed(seed)
    eps = (config.init_std * torch.randn(B, K, Z, generator=gen, dtype=torch.float64)).float()
    eps = eps.double().to(dev)  # float32 values: the ones the logs store

    sc, accepted, reason = edit(bases, slots, eps, model, ecfg)
    feasible_eps = eps.clone()  # the last eps whose edits all passed (or eps_0)
    nan = torch.full((B, budget), float("nan"), dtype=torch.float64, device=dev)
    trace = StriveTrace(
        nan.clone(),
        nan.clone(),
        nan.clone(),
        torch.zeros(B, budget, dtype=torch.bool, device=dev),
        torch.zeros(B, budget, dtype=torch.bool, device=dev),
    )
    hits = torch.zeros(B, budget, dtype=torch.bool, device=dev)
    used = torch.zeros(B, dtype=torch.long, device=dev)
    best_eps, best_acc, best_reason = eps.clone(), accepted.clone(), reason.clone()
    best_gap = torch.full((B,), float("inf"), dtype=torch.float64, device=dev)
    best_hit = torch.zeros(B, dtype=torch.bool, device=dev)
    best_drive: Rollout | None = None
    active = torch.ones(B, dtype=torch.bool, device=dev)
    for r in range(budget):
        rows = active.nonzero()[:, 0]
        if rows.numel() == 0:
            break
        sub = sc.index(rows)
        out = drive(sub, planner, traffic)
        hit = out.collided_at_fault & ~out.invalid
        gap = closest_gap(out, sub)
        gap = torch.where(out.invalid | ~torch.isfinite(gap), torch.full_like(gap, WORST_GAP), gap)
        hits[rows, r], used[rows], trace.gap[rows, r] = hit, used[rows] + 1, gap

        # The row's answer so far: its first at-fault hit, else its smallest gap (the rule
        # of worst_of_budget, folded: the answer so far is try 0, this round try 1).
        pair = torch.stack([best_hit[rows], hit], 1), torch.stack([best_gap[rows], gap], 1)
        better = worst_of_budget(*pair) == 1
        upd = rows[better]
        best_eps[upd], best_acc[upd], best_reason[upd] = eps[upd], accepted[upd], reason[upd]
        best_gap[upd], best_hit[upd] = gap[better], hit[better]
        if best_drive is None:  # the first round drives every row, in order
            best_drive = out
        else:
            best_drive = _put(best_drive, upd, out, better)
        if config.stop_on_collision:
            active &= ~best_hit
        if r == budget - 1:
            break

        # Inner loop on the rows still searching, against this round's drive.
        go = active[rows]
        rows = rows[go]
        if rows.numel() == 0:
            break
        part = _rows(out, go)
        proxy = make_proxy(part, sub.index(go.nonzero()[:, 0]), n, config.av_front_only, il)
        sub_ctx = [_ctx_rows(c, rows) for c in ctx]
        new, before, after = optimise(
            model, sub_ctx, eps[rows], slots[rows], proxy, sc.index(rows), geom.rows(rows), config
        )
        trace.adv_before[rows, r], trace.adv_after[rows, r] = before["adv"], after["adv"]

        # Feasibility filter: backtrack rejected rows towards their last feasible eps.
        cand = eps.clone()
        cand[rows] = new
        ok = torch.zeros(B, dtype=torch.bool, device=dev)
        for j in range(config.backtracks + 1):
            sc_c, acc_c, why_c = edit(bases, slots, cand, model, ecfg)
            passed = (acc_c | (slots < 0)).all(1)
            if j == 0:
                trace.feasible[rows, r] = passed[rows]
            take = passed & ~ok
            take[~active] = False
            sc = merge_rows(sc, sc_c, take)
            eps[take], accepted[take], reason[take] = cand[take], acc_c[take], why_c[take]
            feasible_eps[take] = cand[take]
            ok |= take
            if bool(ok[rows].all()):
                break
            cand = ((cand + feasible_eps) / 2).float().double()
        lost = rows[~ok[rows]]
        trace.kept[lost, r] = True

    final, acc_f, why_f = edit(bases, slots, best_eps, model, ecfg)
    logs = []
    params = best_eps.float().cpu().tolist()
    for b in range(B):  # host-side bookkeeping
        recs = tuple(
            EditRecord(
                op=latent.LATENT_OP,
                agent=int(slots[b, k]),
                params=tuple(params[b][k]),
                seed=0,
                accepted=bool(acc_f[b, k]),
                reason=int(why_f[b, k]),
                slot=int(slots[b, k]) if bool(acc_f[b, k]) else -1,
            )
            for k in range(K)
        )
        logs.append(EditLog(ids[b], recs))
    result = SearchResult(
        final=final,
        logs=logs,
        drive=best_drive,
        rollouts=used,
        objective=best_gap,
        best_so_far=best_so_far(hits),
    )
    return result, trace
