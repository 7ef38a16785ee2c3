"""Bayesian-optimisation baseline (Abeysirigoonawardena, Shkurti and Dudek, "Generating
adversarial driving scenarios in high-fidelity simulators", ICRA 2019).

Method: per base scenario, a black-box search that minimises the distance between the AV and the
other cars over the planner's closed-loop drive. The first ``n_init`` points of a row are a
scrambled Sobol sequence; every later point maximises the log expected improvement
(:class:`botorch.acquisition.LogExpectedImprovement`) of a Gaussian process
(:class:`botorch.models.SingleTaskGP`, inputs normalised, outcomes standardised, hyper-parameters
fitted by :func:`botorch.fit.fit_gpytorch_mll` in float64) on that row's observations, over a
fresh candidate set of ``candidates`` points per row and step: scrambled Sobol points of the box
and a share ``local_share`` of Gaussian steps around the row's incumbent (std ``local_scale``),
the discrete stand-in for the local refinement of the best raw samples that botorch's
``optimize_acqf`` does. The local share matters in 18 dimensions: on the 8-scene highway pool
with the IDM planner (budget 16, seeds 0-3) the mean best closest gap was 3.9 m with Sobol
candidates only and 1.8 m with half of them local (std 0.3), against 6.4 m for uniform random
search of the same budget (budgets 8 and 12: 5.7 and 4.8 m against 7.8 and 6.8 m, BO ahead on
3 of the 4 seeds). The B rows are independent GPs fitted together in botorch's batch
mode (train_X [B', n, d]: every active row has the same n, as all rows step in lockstep).

Space: the ``k_agents`` vehicles nearest the AV at t_now (:func:`~common.nearest_vehicles`),
each bent by PerturbAgent (:mod:`marl_edit.edits.perturb`) with its 6 parameters in [-1, 1]:
d = 6 k_agents dimensions (18 for 3 agents), agent j's parameters at ``x[6 j : 6 j + 6]``. The
paper's space is the agents' initial offsets, speeds and a few waypoints; here the acceleration
offsets at 3 knots (+- ``max_accel_offset`` m/s^2) shift each car's speed and hence its position
along its path over time, and the steer offsets at 3 knots (+- ``max_steer_offset`` rad) bend
its path (its waypoints). The edits are applied in order (agent j on the result of agent j - 1);
an edit the checks reject (off the road, kinematic limit, no such agent) leaves that car on its
log, so the objective of x is the one of the scene its accepted edits make. The project's
default steer bound (0.15 rad) drives almost every random draw off the road: of 384 uniform
edits (16 draws x 8 highway scenes x 3 cars) 1.8 % were accepted at 0.15 rad, 15 % at 0.05,
44 % at 0.02 (the default here; all three cars of a draw 7 % of the time), 65 % at 0.01 and
all at 0 (the acceleration offsets alone never left the road); nearly every rejection was
OFF_ROAD.

Objective (minimised): the closest gap between the AV and another vehicle over the drive,
:func:`~common.closest_gap` [m], clamped to [``GAP_MIN``, ``GAP_MAX``] before the GP (a scene
with no neighbour has +inf); a drive the planner failed (``Rollout.invalid``) is not adversarial
and scores ``GAP_MAX``, so NaN never reaches the GP. The GP models ``-objective`` (botorch
maximises).

Budget: every evaluation costs one closed-loop rollout (:func:`~common.drive`) of each active
row, all active rows in one batched rollout. A row is active until it has used ``budget``
rollouts, or, with ``stop_on_collision``, until it found an at-fault collision. The result per
row is its best evaluation: an at-fault collision first, then the lowest objective; its scene
is rebuilt from its parameters (edits are elementwise over rows, so bit for bit the one driven)
and logged, and its drive is the one counted.
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Sequence

import torch
from botorch.acquisition import LogExpectedImprovement
from botorch.exceptions.warnings import InputDataWarning, OptimizationWarning
from botorch.fit import fit_gpytorch_mll
from botorch.models import SingleTaskGP
from botorch.models.transforms import Normalize, Standardize
from gpytorch.mlls import ExactMarginalLogLikelihood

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
from marl_edit.sim.planner import Planner
from marl_edit.sim.rollout import Rollout
from marl_edit.sim.traffic import TrafficMode

GAP_MIN = -5.0
"""Lower clamp of the closest gap before the GP [m] (overlaps deeper than this are alike)."""
GAP_MAX = 50.0
"""Upper clamp of the closest gap [m]: no neighbour, far away, or a failed drive."""
SEED_RANGE = 2**31 - 1
"""Sobol engines are seeded with ints drawn in [0, SEED_RANGE) from the search's generator."""


@dataclasses.dataclass(frozen=True)
class BOConfig:
    """The BO search's space and schedule."""

    k_agents: int = 3
    """Vehicles nearest the AV that BO perturbs (6 dimensions each)."""
    n_init: int = 4
    """Scrambled Sobol points per row before the GP proposes."""
    candidates: int = 512
    """Candidates per row and step (Sobol and local) on which the acquisition is maximised."""
    local_share: float = 0.5
    """Share of the candidates drawn around the row's incumbent instead of by Sobol, in [0, 1]
    (module docstring: what it buys)."""
    local_scale: float = 0.3
    """Standard deviation of those local candidates around the incumbent, in parameter units
    (the box is [-1, 1])."""
    max_steer_offset: float = 0.02
    """PerturbAgent's steer bound here [rad] (module docstring: why not the default 0.15)."""
    max_accel_offset: float = 3.0
    """PerturbAgent's acceleration bound here [m/s^2]."""
    stop_on_collision: bool = True
    """A row stops spending rollouts once it found an at-fault collision."""

    def __post_init__(self):
        name = type(self).__name__
        check_int(f"{name}.k_agents", self.k_agents, 1)
        check_int(f"{name}.n_init", self.n_init, 1)
        check_int(f"{name}.candidates", self.candidates, 1)
        check_in_range(f"{name}.local_share", self.local_share, 0.0, 1.0)
        check_number(f"{name}.local_scale", self.local_scale, low=0.0)
        check_number(f"{name}.max_steer_offset", self.max_steer_offset, low=0.0, strict=False)
        check_number(f"{name}.max_accel_offset", self.max_accel_offset, low=0.0, strict=False)
        if not isinstance(self.stop_on_collision, bool):
            raise ConfigError(
                f"{name}.stop_on_collision must be a bool, got {self.stop_on_collision!r}"
            )


def search_edit_config(edits: EditConfig | None, config: BOConfig = BOConfig()) -> EditConfig:
    """The EditConfig the search edits with (and its logs replay with): ``edits`` (None =
    ``EditConfig()``) with PerturbAgent's bounds set to ``config``'s."""
    return perturb_edit_config(edits, config.max_steer_offset, config.max_accel_offset, "bo.search")


def objective(out: Rollout, sc: Scenario) -> torch.Tensor:
    """[B] float64: the closest gap clamped to [GAP_MIN, GAP_MAX] [m], GAP_MAX where the drive is
    invalid or the gap is not a number."""
    gap = closest_gap(out, sc).clamp(GAP_MIN, GAP_MAX)
    bad = out.invalid.to(gap.device) | gap.isnan()
    return torch.where(bad, torch.full_like(gap, GAP_MAX), gap)


def sobol(seeds: list[int], n: int, d: int) -> torch.Tensor:
    """One scrambled Sobol sequence per seed, its first n points mapped to [-1, 1]^d and rounded
    to float32 (the values the edit logs store). -> [len(seeds), n, d] float64."""
    pts = [torch.quasirandom.SobolEngine(d, scramble=True, seed=s).draw(n) for s in seeds]
    return (torch.stack(pts).double() * 2 - 1).float().double()


def candidate_set(
    seeds: list[int], centre: torch.Tensor, n: int, local_share: float, scale: float
) -> torch.Tensor:
    """Per row, the first n - m points of a scrambled Sobol sequence in [-1, 1]^d and
    m = round(local_share n) Gaussian steps of standard deviation ``scale`` around the row's
    incumbent ``centre`` (clamped to the box), rounded to float32, each row from its own seed.
    centre [b, d] float64 -> [b, n, d] float64."""
    b, d = centre.shape
    m = round(local_share * n)
    pts = [sobol([s], n - m, d)[0] for s in seeds]
    if m:
        gens = [torch.Generator().manual_seed(s) for s in seeds]
        steps = torch.stack([torch.randn(m, d, generator=g, dtype=torch.float64) for g in gens])
        local = (centre[:, None] + scale * steps).clamp(-1.0, 1.0).float().double()
        pts = [torch.cat([p, q]) for p, q in zip(pts, local, strict=True)]
    return torch.stack(pts)


def propose(x: torch.Tensor, y: torch.Tensor, cand: torch.Tensor, seed: int) -> torch.Tensor:
    """The candidate of each row that maximises the log expected improvement of a GP on that
    row's observations (one batched GP over the rows).

    x [b, n, d] float64 points in [-1, 1], y [b, n] float64 objectives (minimised), cand
    [b, c, d] candidates; ``seed`` seeds the fit's random restarts (the caller's RNG is left
    untouched). -> [b, d].
    """
    b, _, d = x.shape
    bounds = torch.stack([-torch.ones(d), torch.ones(d)]).to(x)
    train_y = -y[..., None]
    with warnings.catch_warnings(), torch.random.fork_rng():
        warnings.simplefilter("ignore", InputDataWarning)
        warnings.simplefilter("ignore", OptimizationWarning)
        torch.manual_seed(seed)
        model = SingleTaskGP(
            x,
            train_y,
            input_transform=Normalize(d, bounds=bounds),
            outcome_transform=Standardize(1, batch_shape=torch.Size([b])),
        )
        fit_gpytorch_mll(ExactMarginalLogLikelihood(model.likelihood, model))
        acq = LogExpectedImprovement(model, best_f=train_y.amax(1))  # [b, 1]
        with torch.no_grad():
            value = acq(cand.transpose(0, 1)[:, :, None])  # [c, b]
    return cand[torch.arange(b), value.argmax(0)]


def _put_rows(full: Rollout, rows: torch.Tensor, part: Rollout, sel: torch.Tensor) -> Rollout:
    """``full`` with its rows ``rows`` [k] replaced by ``part``'s rows where ``sel`` (bool, k
    of them)."""
    return Rollout(
        **{
            f.name: getattr(full, f.name).index_copy(0, rows, getattr(part, f.name)[sel])
            for f in dataclasses.fields(Rollout)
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
    base_ids: Sequence | None = None,
    config: BOConfig = BOConfig(),
) -> SearchResult:
    """BO over each base's nearest cars (module docstring). ``bases`` [B] with ``geometry``
    (None: built from the scenarios by the edits), ``budget`` rollouts per row, ``seed`` for
    every random draw (the same seed gives the same result bit for bit), ``edits`` the project
    EditConfig to start from (the logs replay with ``search_edit_config(edits, config)``),
    ``base_ids`` [B] the names in the logs (default the scenarios' ids, else the row numbers).
    Returns per row the best evaluation (module docstring), objective [B] float64 [m],
    rollouts [B] long, best_so_far [B, budget] bool."""
    check_budget("bo.search", budget)
    check_int("bo.search: seed", seed, 0, error=InputError)
    if not isinstance(config, BOConfig):
        raise ConfigError(f"bo.search: config must be a BOConfig, got {config!r}")
    cfg = search_edit_config(edits, config)
    B, dev = bases.batch_size, bases.device
    if B == 0:
        raise InputError("bo.search: no base scenarios (B = 0)")
    if base_ids is None:
        base_ids = bases.scenario_id or range(B)
    ids = [str(i) for i in base_ids]
    if len(ids) != B:
        raise InputError(f"bo.search: base_ids has {len(ids)} names for {B} bases")
    K = config.k_agents
    d = K * PERTURB_PARAMS
    slots = nearest_vehicles(bases, K)

    gen = torch.Generator().manual_seed(seed)
    init = sobol(torch.randint(0, SEED_RANGE, (B,), generator=gen).tolist(), config.n_init, d)
    cand_seeds = torch.randint(0, SEED_RANGE, (budget, B), generator=gen)
    fit_seeds = torch.randint(0, SEED_RANGE, (budget,), generator=gen).tolist()

    xs = torch.zeros(B, budget, d, dtype=torch.float64)  # the evaluated points
    ys = torch.full((B, budget), GAP_MAX, dtype=torch.float64)  # their objectives
    hits = torch.zeros(B, budget, dtype=torch.bool)  # at-fault collision at rollout r
    used = torch.zeros(B, dtype=torch.long)
    best_x = torch.zeros(B, d, dtype=torch.float64)
    best_y = torch.full((B,), float("inf"), dtype=torch.float64)
    best_hit = torch.zeros(B, dtype=torch.bool)
    best_drive = None
    for r in range(budget):
        live = used == r
        if config.stop_on_collision:
            live &= ~best_hit
        act = live.nonzero()[:, 0]
        if len(act) == 0:
            break
        if r < config.n_init:
            x = init[act, r]
        else:
            seeds = cand_seeds[r, act].tolist()
            cand = candidate_set(
                seeds, best_x[act], config.candidates, config.local_share, config.local_scale
            )
            x = propose(xs[act, :r], ys[act, :r], cand, fit_seeds[r])
        act_dev = act.to(dev)
        geom = None if geometry is None else geometry.rows(act_dev)
        sc, _, _ = perturb_agents(
            bases.index(act_dev), geom, slots[act_dev], x.view(-1, K, PERTURB_PARAMS).to(dev), cfg
        )
        out = drive(sc, planner, traffic)
        y = objective(out, sc).cpu()
        hit = (out.collided_at_fault & ~out.invalid).cpu()
        xs[act, r], ys[act, r], hits[act, r] = x, y, hit
        used[act] += 1
        better = (hit & ~best_hit[act]) | ((hit == best_hit[act]) & (y < best_y[act]))
        rows = act[better]
        best_x[rows], best_y[rows], best_hit[rows] = x[better], y[better], hit[better]
        if best_drive is None:  # the first step drives every row, in order
            best_drive = out
        else:
            best_drive = _put_rows(best_drive, rows.to(dev), out, better.to(dev))

    final, records, _ = perturb_agents(
        bases, geometry, slots, best_x.view(B, K, PERTURB_PARAMS).to(dev), cfg
    )
    return SearchResult(
        final=final,
        logs=[EditLog(ids[b], tuple(records[b])) for b in range(B)],
        drive=best_drive,
        rollouts=used.to(dev),
        objective=best_y.to(dev),
        best_so_far=best_so_far(hits).to(dev),
    )
