"""AdvSim (Wang et al., CVPR 2021): perturb nearby actors' trajectories through a kinematic
bicycle and search the perturbation with a black-box optimiser against an adversarial cost.

Method. The K actors nearest the AV at t_now (:func:`~marl_edit.search.common.nearest_vehicles`)
are each bent by the project's PerturbAgent (:mod:`marl_edit.edits.perturb`: acceleration and
front-wheel angle offsets at 3 knots, integrated through the kinematic bicycle and clamped to the
kinematic limits, so every candidate is physically plausible; an edit whose box leaves the road
is rejected and its actor keeps its log). A candidate is the K x 6 parameters in [-1, 1]
(D = 6 K); each costs one closed-loop planner rollout (:func:`~marl_edit.search.common.drive`).

Cost of a candidate (lower = more adversarial; float64):

    cost = gap - w_collision hit + w_actor_collision n_actor + w_deviation dev + w_rejected n_rej

- ``gap``: :func:`~marl_edit.search.common.closest_gap` of the drive between the AV and the
  perturbed actors [m] (AdvSim's closeness term; restricted to the actors the search moves, so
  it responds to every candidate even where an untouched car is the closest);
- ``hit``: the AV had an at-fault collision (AdvSim's collision term, a bonus);
- ``n_actor``: perturbed actors (accepted edits) whose box overlaps another non-AV agent's box
  (exact SAT, :func:`~marl_edit.sim.collision.overlap_with`) at any simulated step after t_now;
- ``dev``: mean over the K perturbed slots of each actor's mean displacement from its logged
  future [m] (where the log is valid; a rejected edit displaces 0 m);
- ``n_rej``: edits the project's checks rejected (off road, kinematic limit).

An invalid drive (``Rollout.invalid``: the planner failed) and a non-finite cost (no neighbour:
gap = +inf) score :data:`WORST_COST`, so no NaN or inf enters the optimiser; an invalid drive is
never a hit.

Optimiser: an elitist cross-entropy method, batched over rows and population. Per row a
diagonal Gaussian N(mean, std^2) over the D parameters starts at mean 0 (the logged
trajectories, as AdvSim initialises its perturbation at zero) and std ``init_std``; each
generation draws P candidates per row (clamped to [-1, 1]), scores all B x P of them in one
batched rollout, keeps the m = max(1, round(elite P)) lowest-cost candidates among the previous
elites and the new ones (so the best elite cost never rises and no elite is re-scored), and
refits mean and std (floored at ``min_std``) to them. The row's answer is its best scored
candidate: an at-fault collision first (the lowest-cost one), else the lowest cost.

Why init_std 1.0, elite 0.5, min_std 0.3 (measured on the 8-base highway pool, IDMPlanner,
replay traffic, budget 64, seeds 0-2, mean closest gap of the finals): the adversarial optima
lie on the bounds (hard braking, full steer), which a clamped N(0, 1) reaches in its first
generation; with init_std 0.5, elite 0.25, min_std 0.05 the elites collapse onto the near-zero
perturbations of the flat start (gap 5.4 m, worse than uniform random search's 2.9 m on the
same cost), with these values 0.4 m.

Budget accounting (:func:`split_budget`): a row's budget R buys G = floor(R / P) generations
of P = min(population, R) candidates, one rollout each (the default population 8 at R = 8: one
generation, a single draw that is never refitted; :func:`population_for` gives the population of
at least two generations, as ``marl-edit eval`` runs it); with ``stop_on_collision`` a row stops after the generation in
which it found an at-fault collision (all P rollouts of that generation count). ``rollouts`` is
P times the generations a row ran, at most R; ``best_so_far`` marks rollout g P + j of row b
for candidate j of generation g.

Faithful to the paper: the actors, the bicycle-model parameterisation with bounded control
offsets, the cost terms (collision, closeness, actor-actor collision, off-road and deviation
penalties) and black-box search. Differs: the optimiser (the paper compared Bayesian
optimisation, a genetic algorithm and random search; this project's ``bo`` baseline is BO, so
this one runs a batched evolution strategy), the scale (a few actors, 3 knots per control
channel, budgets of tens of rollouts instead of the paper's LiDAR simulation in the loop), and
off-road is a hard check of PerturbAgent (rejected edit plus penalty) rather than a soft cost.
The default steer bound is 0.02 rad, not the project's 0.15 rad (at 0.15 rad 97 % of uniform
perturbations of an actor leave the road on the highway pool): at 0.02 rad and 3 m/s^2, 48 % of
uniform draws and 38 % of the first generation's clamped N(0, 1) draws per actor pass every
check (the rest leave the road); ``w_rejected`` steers the search to accepted edits (14 of the
16 edits of the finals at budget 32, seed 0).

Cost: about 0.24 s per generation at B = 8, P = 8 (64 rollouts of 5 s, one CPU thread).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import torch

from marl_edit.config import ConfigError
from marl_edit.config.fields import check_in_range, check_int, check_number
from marl_edit.edits.apply import EditConfig
from marl_edit.edits.log import EditLog
from marl_edit.errors import InputError
from marl_edit.geometry.lanes import LaneGeometry
from marl_edit.scenario import Scenario
from marl_edit.search.common import (
    PERTURB_PARAMS,
    SearchResult,
    best_so_far,
    check_budget,
    closest_gap,
    drive,
    nearest_vehicles,
    perturb_agents,
    perturb_edit_config,
)
from marl_edit.sim.collision import overlap_with
from marl_edit.sim.planner import Planner
from marl_edit.sim.rollout import Rollout
from marl_edit.sim.traffic import TrafficMode

WORST_COST = 1e6
"""Cost of an invalid drive or a non-finite cost (no neighbour), above any real cost."""
NON_NEGATIVE = (
    "max_steer_offset",
    "max_accel_offset",
    "w_collision",
    "w_actor_collision",
    "w_deviation",
    "w_rejected",
)
"""The :class:`AdvSimConfig` fields that must be finite and >= 0."""


@dataclasses.dataclass(frozen=True)
class AdvSimConfig:
    """AdvSim's actors, optimiser, perturbation bounds and cost weights."""

    k_agents: int = 2
    """Actors perturbed per scenario, nearest the AV at t_now first."""
    population: int = 8
    """Candidates per row and generation (P = min(population, budget))."""
    elite: float = 0.5
    """Share of the population kept as elites each generation, in (0, 1]."""
    init_std: float = 1.0
    """Initial std of the search distribution in the [-1, 1] parameter space."""
    min_std: float = 0.3
    """Floor of the refitted std (keeps a small population from collapsing)."""
    max_steer_offset: float = 0.02
    """PerturbAgent's front-wheel angle offset bound [rad]."""
    max_accel_offset: float = 3.0
    """PerturbAgent's acceleration offset bound [m/s^2]."""
    w_collision: float = 10.0
    """Bonus (subtracted) for an at-fault AV collision."""
    w_actor_collision: float = 5.0
    """Penalty per perturbed actor overlapping another non-AV agent at some step."""
    w_deviation: float = 0.1
    """Penalty per metre of mean displacement of the perturbed actors from their log [1/m]."""
    w_rejected: float = 5.0
    """Penalty per perturbation the project's checks reject (off road, kinematic limit)."""
    stop_on_collision: bool = True
    """A row stops searching after the generation that found an at-fault collision."""

    def __post_init__(self):
        name = type(self).__name__
        check_int(f"{name}.k_agents", self.k_agents, 1)
        check_int(f"{name}.population", self.population, 1)
        check_in_range(f"{name}.elite", self.elite, 0.0, 1.0, lo_open=True)
        check_number(f"{name}.init_std", self.init_std, low=0.0)
        check_number(f"{name}.min_std", self.min_std, low=0.0)
        for f in NON_NEGATIVE:
            check_number(f"{name}.{f}", getattr(self, f), low=0.0, strict=False)
        if not isinstance(self.stop_on_collision, bool):
            raise ConfigError(
                f"{name}.stop_on_collision must be a bool, got {self.stop_on_collision!r}"
            )


def split_budget(budget: int, population: int) -> tuple[int, int]:
    """(P, G): a row's ``budget`` buys G = floor(budget / P) generations of
    P = min(population, budget) candidates."""
    check_budget("advsim.split_budget", budget)
    check_int("advsim.split_budget: population", population, 1, InputError)
    P = min(population, budget)
    return P, budget // P


def population_for(budget: int, population: int, generations: int = 2) -> int:
    """The largest population <= ``population`` with which ``budget`` buys at least
    ``generations`` generations: min(population, budget // generations), at least 1 (a budget
    below ``generations`` buys fewer: :func:`split_budget` says how many)."""
    check_budget("advsim.population_for", budget)
    check_int("advsim.population_for: population", population, 1, InputError)
    check_int("advsim.population_for: generations", generations, 1, InputError)
    return max(1, min(population, budget // generations))


def search_edit_config(edits: EditConfig | None, config: AdvSimConfig) -> EditConfig:
    """The edit config AdvSim perturbs (and a replay must use): ``edits`` (None: the default)
    with the perturbation bounds of ``config``."""
    return perturb_edit_config(
        edits, config.max_steer_offset, config.max_accel_offset, "advsim.search"
    )


def actor_overlaps(
    out: Rollout, sc: Scenario, slots: torch.Tensor, accepted: torch.Tensor
) -> torch.Tensor:
    """Perturbed actors (slots [B, K], accepted [B, K]) whose simulated box overlaps another
    agent's other than the AV's at some step after t_now. -> long [B]."""
    B, N = out.agent_valid.shape[:2]
    box = torch.cat(
        [
            out.agent_state[..., :3],
            sc.agent_size[:, :, None].expand(-1, -1, out.agent_state.shape[2], -1),
        ],
        -1,
    )
    box = box.transpose(1, 2)  # [B, H + 1, N, 5]
    valid = out.agent_valid.transpose(1, 2).clone()  # [B, H + 1, N]
    valid[:, 0] = False  # t_now: the log, untouched
    valid[:, :, 0] = False  # the AV
    ar, n = torch.arange(B, device=box.device), torch.arange(N, device=box.device)
    count = torch.zeros(B, dtype=torch.long, device=box.device)
    for k in range(slots.shape[1]):  # K actors, each batched over rows and steps
        s = slots[:, k].clamp(min=0)
        own = box[ar, :, s]  # [B, H + 1, 5]
        others = valid & (n[None, None] != s[:, None, None])
        hit = overlap_with(own[:, :, None], box, others)[:, :, 0].any(-1).any(-1)
        count += (hit & accepted[:, k] & (slots[:, k] >= 0)).long()
    return count


def deviation(sc: Scenario, base: Scenario, slots: torch.Tensor) -> torch.Tensor:
    """Mean over the slots [B, K] (-1: none) of each actor's mean displacement from its logged
    future where the log is valid [m]; 0 where a row has no slot. -> float64 [B]."""
    t0, ar = sc.t_now, torch.arange(sc.batch_size, device=sc.device)
    total = torch.zeros(sc.batch_size, dtype=torch.float64, device=sc.device)
    for k in range(slots.shape[1]):
        s = slots[:, k].clamp(min=0)
        d = (sc.agent_xy[ar, s, t0 + 1 :] - base.agent_xy[ar, s, t0 + 1 :]).double().norm(dim=-1)
        ok = base.agent_valid[ar, s, t0 + 1 :]
        mean = (d * ok).sum(-1) / ok.sum(-1).clamp(min=1)
        total += torch.where(slots[:, k] >= 0, mean, torch.zeros_like(mean))
    return total / (slots >= 0).sum(1).clamp(min=1)


def candidate_cost(
    out: Rollout,
    sc: Scenario,
    base: Scenario,
    slots: torch.Tensor,
    accepted: torch.Tensor,
    config: AdvSimConfig,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The cost (module docstring) and the at-fault hit of each drive ``out`` of the perturbed
    scenarios ``sc`` of ``base`` (slots / accepted [B, K]). -> (float64 [B], bool [B])."""
    hit = out.collided_at_fault & ~out.invalid
    ar = torch.arange(sc.batch_size, device=sc.device)
    perturbed = torch.zeros_like(out.agent_valid[:, :, 0])
    for k in range(slots.shape[1]):
        perturbed[ar, slots[:, k].clamp(min=0)] |= slots[:, k] >= 0
    gap = closest_gap(
        dataclasses.replace(out, agent_valid=out.agent_valid & perturbed[..., None]), sc
    )
    rejected = ((slots >= 0) & ~accepted).sum(1)
    cost = (
        gap
        - config.w_collision * hit.double()
        + config.w_actor_collision * actor_overlaps(out, sc, slots, accepted).double()
        + config.w_deviation * deviation(sc, base, slots)
        + config.w_rejected * rejected.double()
    )
    bad = out.invalid | ~torch.isfinite(cost)
    return torch.where(bad, torch.full_like(cost, WORST_COST), cost), hit


def _take(r: Rollout, idx: torch.Tensor) -> Rollout:
    return Rollout(
        **{f.name: getattr(r, f.name).index_select(0, idx) for f in dataclasses.fields(r)}
    )


def _put(r: Rollout, rows: torch.Tensor, new: Rollout) -> Rollout:
    return Rollout(
        **{
            f.name: getattr(r, f.name).index_copy(0, rows, getattr(new, f.name))
            for f in dataclasses.fields(r)
        }
    )


def search(
    bases: Scenario,
    geometry: LaneGeometry | None,
    planner: Planner,
    *,
    budget: int,
    seed: int,
    traffic: TrafficMode,
    edits: EditConfig | None = None,
    base_ids: Sequence[str] | None = None,
    config: AdvSimConfig = AdvSimConfig(),
) -> SearchResult:
    """AdvSim on B base scenarios, ``budget`` rollouts per row (module docstring)."""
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
    )[0]


def search_with_trace(
    bases: Scenario,
    geometry: LaneGeometry | None,
    planner: Planner,
    *,
    budget: int,
    seed: int,
    traffic: TrafficMode,
    edits: EditConfig | None = None,
    base_ids: Sequence[str] | None = None,
    config: AdvSimConfig = AdvSimConfig(),
) -> tuple[SearchResult, torch.Tensor]:
    """:func:`search`, and the lowest elite cost of each row after each generation, float64
    [B, G] (G = floor(budget / P); a stopped row repeats its last value)."""
    check_budget("advsim.search", budget)
    if not isinstance(config, AdvSimConfig):
        raise InputError(f"advsim.search: config must be an AdvSimConfig, got {config!r}")
    B, dev = bases.batch_size, bases.device
    if base_ids is None:
        base_ids = bases.scenario_id if len(bases.scenario_id) == B else [str(b) for b in range(B)]
    if len(base_ids) != B:
        raise InputError(f"advsim.search: base_ids has {len(base_ids)} names for {B} bases")
    ecfg = search_edit_config(edits, config)
    P, G = split_budget(budget, config.population)
    m = max(1, round(config.elite * P))
    K = config.k_agents
    D = K * PERTURB_PARAMS
    slots = nearest_vehicles(bases, K)  # [B, K]
    gen = torch.Generator().manual_seed(seed)

    mean = torch.zeros(B, D, device=dev)
    std = torch.full((B, D), config.init_std, device=dev)
    elite_x = torch.zeros(B, m, D, device=dev)
    elite_c = torch.full((B, m), float("inf"), dtype=torch.float64, device=dev)
    best_x = torch.zeros(B, D, device=dev)
    best_c = torch.full((B,), float("inf"), dtype=torch.float64, device=dev)
    best_hit = torch.zeros(B, dtype=torch.bool, device=dev)
    best_drive: Rollout | None = None
    hits = torch.zeros(B, budget, dtype=torch.bool, device=dev)
    used = torch.zeros(B, dtype=torch.long, device=dev)
    trace = torch.zeros(B, G, dtype=torch.float64, device=dev)
    active = torch.ones(B, dtype=torch.bool, device=dev)

    for g in range(G):
        eps = torch.randn(B, P, D, generator=gen).to(dev)  # drawn for every row: same stream
        rows = active.nonzero()[:, 0]
        A = rows.numel()
        if A > 0:
            x = (mean[rows, None] + std[rows, None] * eps[rows]).clamp(-1.0, 1.0)  # [A, P, D]
            rep = rows.repeat_interleave(P)
            base = bases.index(rep)
            geom = geometry.rows(rep) if geometry is not None else None
            sc, _, acc = perturb_agents(base, geom, slots[rep], x.reshape(A * P, K, -1), ecfg)
            out = drive(sc, planner, traffic)
            cost, hit = candidate_cost(out, sc, base, slots[rep], acc, config)
            cost, hit = cost.view(A, P), hit.view(A, P)
            hits[rows, g * P : (g + 1) * P] = hit
            used[rows] += P

            # The generation's best: an at-fault hit first (lowest cost), else the lowest cost.
            any_hit = hit.any(1)
            j = torch.where(any_hit, torch.where(hit, cost, float("inf")).argmin(1), cost.argmin(1))
            ar = torch.arange(A, device=dev)
            c_new, prev_hit, prev_c = cost[ar, j], best_hit[rows], best_c[rows]
            better = (any_hit & ~prev_hit) | ((any_hit == prev_hit) & (c_new < prev_c))
            take = better.nonzero()[:, 0]
            upd = rows[take]
            best_x[upd], best_c[upd], best_hit[upd] = x[take, j[take]], c_new[take], any_hit[take]
            chosen = _take(out, take * P + j[take])
            best_drive = chosen if best_drive is None else _put(best_drive, upd, chosen)

            # Elitist CEM refit: the m best of the previous elites and the new candidates.
            pool_c = torch.cat([elite_c[rows], cost], 1)
            pool_x = torch.cat([elite_x[rows], x], 1)
            keep = pool_c.topk(m, dim=1, largest=False).indices  # sorted, lowest first
            elite_c[rows] = pool_c.gather(1, keep)
            elite_x[rows] = pool_x.gather(1, keep[..., None].expand(-1, -1, D))
            mean[rows] = elite_x[rows].mean(1)
            std[rows] = elite_x[rows].std(1, correction=0).clamp(min=config.min_std)
        trace[:, g] = elite_c[:, 0]
        if config.stop_on_collision:
            active &= ~best_hit

    final, records, _ = perturb_agents(bases, geometry, slots, best_x.view(B, K, -1), ecfg)
    logs = [EditLog(str(base_ids[b]), tuple(records[b])) for b in range(B)]
    result = SearchResult(
        final=final,
        logs=logs,
        drive=best_drive,
        rollouts=used,
        objective=best_c,
        best_so_far=best_so_far(hits),
    )
    return result, trace
