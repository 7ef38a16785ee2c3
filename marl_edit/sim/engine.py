"""The steppable simulator: ``reset``, ``reset_where``, ``observe`` and ``step`` over an explicit,
batched :class:`SimState`.

From ``t_now`` on, the AV (agent 0) is driven by the planner's actions through the kinematic
bicycle (a continuous action held to highway-env's vehicle bounds, accel +-6 m/s^2 and steer
+-pi/3 rad, the steps that needed it flagged: :func:`marl_edit.sim.bicycle.clip_action`); the
other agents replay their logged trajectories, or, where ``reactive`` is set, are driven by
batched IDM/MOBIL from their state at ``t_now``. Each step checks the AV against every
agent and undrivable region (exact SAT) and the drivable area. A scenario's AV stops moving after
its first collision; the other scenarios go on. Every scenario keeps its own step counter, so a
masked reset (:func:`reset_where`) restarts some scenarios while the others carry on. No Python
loop runs over scenarios.

One step of the closed loop::

    obs = observe(state)                  # what the planner sees
    action = planner.act(obs)             # [B, 2] (accel, steer) or [B] meta-actions
    state, info = step(state, action)     # physics, replay / IDM traffic, collisions
"""

from __future__ import annotations

import dataclasses

import torch

from marl_edit.errors import InputError
from marl_edit.geometry import lanes as L
from marl_edit.scenario import AgentType, Scenario
from marl_edit.scenario.checks import check_scenario
from marl_edit.sim import controllers as C
from marl_edit.sim import idm
from marl_edit.sim.bicycle import bicycle_step, clip_action
from marl_edit.sim.collision import overlap_with
from marl_edit.sim.contact import classify
from marl_edit.sim.observation import KinematicsConfig, kinematics_observation
from marl_edit.sim.planner import ActionKind, Observation
from marl_edit.sim.traffic import TrafficMode, log_path, replay_idm_step


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Static settings of a simulation (the same for every scenario of the batch)."""

    action_kind: ActionKind = ActionKind.CONTINUOUS
    """What the planner's actions are: (accel, steer) or highway-env meta-actions."""
    obs_config: KinematicsConfig = KinematicsConfig()
    """The planner's ``Kinematics`` observation."""
    idm_params: idm.IDMParams = idm.IDMParams()
    """IDM/MOBIL parameters of reactive agents."""
    target_speeds: tuple[float, ...] = C.DEFAULT_TARGET_SPEEDS
    """Speeds [m/s] of the FASTER/SLOWER meta-actions."""
    offroad_margin: float = L.OFFROAD_MARGIN
    """How far a box corner may be outside the drivable area before the AV counts as off road
    [m] (the tolerance of ``sim.rules.offroad`` and the risk model's road check)."""
    compile: str = "auto"
    """Run the closed loop compiled (:mod:`marl_edit.sim.compiled`): ``"on"``, ``"off"``, or
    ``"auto"`` (the ``MARL_EDIT_COMPILE`` environment variable where set, else on CUDA only).
    Read by :func:`~marl_edit.sim.rollout.rollout`; compiled and eager steps agree within
    float32 rounding."""


@dataclasses.dataclass(frozen=True)
class SimState:
    """Everything a step needs, batched over B scenarios. Tensors are never modified in place
    by :func:`step`: it returns a new state (what is fixed at reset, the scenario, its geometry
    and lane tables, is shared by both); it makes no host sync and takes no Python branch on a
    tensor value (``any_*`` and ``common_step`` are host values fixed at reset / counted on the
    host)."""

    scenario: Scenario
    """The scenarios (static context, sizes, logged trajectories)."""
    geometry: L.LaneGeometry
    """Lane segments of ``scenario``."""
    config: SimConfig
    horizon: int
    """Steps after which a scenario is done (its logged future by default)."""
    step: torch.Tensor
    """Steps taken since each scenario was (re)set. Shape: [B] (long)."""
    common_step: int | None
    """The step of every scenario when they all share one (no partial reset yet), else None;
    kept on the host so that an aligned batch reads its logged step as a view."""
    agent_state: torch.Tensor
    """Current (x, y, yaw, speed) of every agent, AV at 0. Shape: [B, N, 4]."""
    agent_valid: torch.Tensor
    """Shape: [B, N]."""
    ego_lane: torch.Tensor
    """Lane the AV is on. Shape: [B]."""
    n_side: torch.Tensor
    """Lanes of the AV's road at reset (normalises the observation's y). Shape: [B]."""
    reactive: torch.Tensor
    """Agents driven by IDM/MOBIL (never the AV). Shape: [B, N]."""
    any_reactive: bool
    """``reactive.any()``, kept on the host so replay-only batches skip the IDM work."""
    reactive_lane: torch.Tensor
    """Lane of each reactive agent. Shape: [B, N]."""
    reactive_target: torch.Tensor
    """MOBIL target lane of each reactive agent. Shape: [B, N]."""
    reactive_speed: torch.Tensor
    """IDM desired speed: the speed at reset, capped by the lane's limit. Shape: [B, N]."""
    log_idm: torch.Tensor
    """Agents that follow their log with IDM braking (``TrafficMode.REPLAY_IDM``). [B, N]."""
    any_log_idm: bool
    """``log_idm.any()``, on the host."""
    any_open_end: bool
    """Some lane of the batch has an open end (``Scenario.lane_open``), on the host: only then
    does a step check whether the AV is off the map rather than off road."""
    log_path_s: torch.Tensor
    """Arc length along each agent's logged path at each step [m]. Shape: [B, N, T]."""
    log_s: torch.Tensor
    """Each agent's arc length along its logged path now [m] (behind ``log_path_s`` at the
    current step when IDM made it brake). Shape: [B, N]."""
    meta: C.MetaActionState | None
    """Targets of a meta-action planner (``config.action_kind`` META), else None. [B, 1] each."""
    meta_speeds: torch.Tensor | None
    """``config.target_speeds`` as a tensor (META planners), built once. Shape: [S]."""
    collided: torch.Tensor
    """The AV has collided (and stopped). Shape: [B]."""
    first_collision: torch.Tensor
    """Step index of the first collision, -1 if none. Shape: [B]."""
    collided_with: torch.Tensor
    """Agent index hit first (>= 1), or -(1 + r) for region r, 0 if none. Shape: [B]."""
    went_offroad: torch.Tensor
    """An AV corner has left the drivable area at some step. Shape: [B]."""
    hit_av: torch.Tensor
    """The AV's state at its first collision (zeros if none). Shape: [B, 4]."""
    hit_box: torch.Tensor
    """The box of the party hit first. Shape: [B, 5]."""
    hit_static: torch.Tensor
    """The party hit first is a region or a static object. Shape: [B]."""
    hit_lane: torch.Tensor
    """The AV's lane at its first collision. Shape: [B]."""
    logged_state: torch.Tensor
    """Logged states, time-major for cheap per-step reads. Shape: [T, B, N, 4]."""
    logged_valid: torch.Tensor
    """Shape: [T, B, N]."""
    is_vehicle: torch.Tensor
    """Rows of the observation's "others" table (agents 1.., then regions) that are vehicles
    (:meth:`AgentType.vehicle_mask`; static objects and regions obey the see-behind filter as
    highway-env's obstacles do). Shape: [B, N - 1 + R]."""
    static_table: torch.Tensor
    """Rows of ``box_table`` that are static (a parked object or a region). [B, N + R]."""
    box_table: torch.Tensor
    """Agents' then regions' boxes now (built by each step, not modified). [B, N + R, 5]."""
    valid_table: torch.Tensor
    """Validity of the rows of ``box_table``. [B, N + R]."""
    region_coords: L.LaneCoords
    """Every region centre's coordinates on every lane, fixed at reset. [B, L, R] each."""
    lane_coords: L.LaneCoords
    """The step's one projection: every agent's coordinates on every lane (``agent_state``),
    then ``region_coords``; read by lane tracking, IDM/MOBIL, the controllers, the observation
    and the planners. [B, L, N + R] each."""
    hit_s: torch.Tensor
    """The AV's arc length on ``hit_lane`` at its first collision (0 if none) [m]. Shape: [B]."""
    decides: bool | None = None
    """On the compiled path, where ``common_step`` is None: whether some scenario may take a
    periodic decision (MOBIL, every ``idm.decision_period`` steps) in the next step, set on
    the host by the compiled stepper from its own count of an aligned batch
    (:func:`~marl_edit.sim.compiled.stepper`). False skips the decision's work; None (every
    other state): unknown, the decision runs masked."""

    @property
    def batch_size(self) -> int:
        return self.agent_state.shape[0]

    @property
    def done(self) -> torch.Tensor:
        """Collided or at the horizon. Shape: [B]."""
        return self.collided | (self.step >= self.horizon)


@dataclasses.dataclass(frozen=True)
class StepInfo:
    """What happened in one :func:`step`. Shapes [B, ...]."""

    action: torch.Tensor
    """Applied (accel, steer) of the AV (a continuous action after clipping). Shape: [B, 2]."""
    collision: torch.Tensor
    """The AV overlaps an agent or region after the step (also after it has stopped). [B]."""
    new_collision: torch.Tensor
    """This step is the AV's first collision. [B]."""
    offroad: torch.Tensor
    """An AV box corner is outside the drivable area after the step. [B]."""
    off_map: torch.Tensor
    """The AV is outside the drivable area beyond an open end of the map after the step (the
    map stops there, the road does not): not counted as off road. [B]."""
    clipped: torch.Tensor
    """The AV's continuous action was outside the vehicle bounds (accel +-6 m/s^2, steer +-pi/3
    rad) and was clipped (:func:`~marl_edit.sim.bicycle.clip_action`); never for meta-actions,
    nor once the AV has collided (its action is no longer applied). [B]."""


def _time_major(sc: Scenario) -> tuple[torch.Tensor, torch.Tensor]:
    state = torch.cat([sc.agent_xy, sc.agent_yaw[..., None], sc.agent_speed[..., None]], -1)
    return state.permute(2, 0, 1, 3).contiguous(), sc.agent_valid.permute(2, 0, 1).contiguous()


def _logged_at(state: SimState, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Logged states at per-scenario time indices t [B] (the next step's; invalid zeros past
    the window)."""
    T = state.logged_state.shape[0]
    if state.common_step is not None:  # aligned batch: a view, no gather
        k = state.scenario.t_now + state.common_step + 1
        if k < T:
            return state.logged_state[k], state.logged_valid[k]
        return torch.zeros_like(state.logged_state[0]), torch.zeros_like(state.logged_valid[0])
    inside = t < T
    rows = torch.arange(t.shape[0], device=t.device)
    tc = t.clamp(max=T - 1)
    s = state.logged_state[tc, rows] * inside[:, None, None]
    return s, state.logged_valid[tc, rows] & inside[:, None]


def reset(
    scenario: Scenario,
    config: SimConfig = SimConfig(),
    *,
    traffic: TrafficMode | str = TrafficMode.REPLAY,
    reactive: bool | torch.Tensor = False,
    horizon: int | None = None,
) -> SimState:
    """Start every scenario at its ``t_now``.

    ``traffic``: how the non-AV agents move (:class:`~marl_edit.sim.traffic.TrafficMode`).
    ``reactive``: True, or a Bool[B, N] mask, makes those non-AV agents IDM/MOBIL drivers
    whatever ``traffic`` says (``traffic=IDM`` is ``reactive=True``).
    ``horizon``: steps until a scenario is done (default: to the end of the logged window).

    The scenario is checked on entry (:func:`~marl_edit.scenario.checks.check_scenario`, one host
    sync): a non-finite value under a valid mask, a bad size, dt or lane index, no lanes, or an
    AV not valid at ``t_now`` raise :class:`~marl_edit.errors.InputError` naming the field.
    """
    if horizon is not None and (isinstance(horizon, bool) or not isinstance(horizon, int)):
        raise InputError(f"sim.reset: horizon must be an int or None, got {horizon!r}")
    sc = check_scenario(scenario, "sim.reset", av_at_now=True, need_lanes=True)
    B, N = sc.batch_size, sc.num_agents
    dev = sc.device
    H = horizon if horizon is not None else sc.num_steps - 1 - sc.t_now
    if H < 1:
        raise InputError(f"sim.reset: horizon must be >= 1, got {H}")
    geom = L.LaneGeometry.from_scenario(sc)
    geom.uniform  # noqa: B018 - its one host sync here, at reset, not in a step
    logged_state, logged_valid = _time_major(sc)
    state, valid = logged_state[sc.t_now], logged_valid[sc.t_now]
    lanes_all = L.closest_lane(geom, state[..., :2], state[..., 2])  # [B, N]
    ego_lane = lanes_all[:, 0]
    n_side = L.count_side_lanes(sc.lane_left, sc.lane_right, ego_lane[:, None])[:, 0]
    is_vehicle = torch.cat(
        [AgentType.vehicle_mask(sc.agent_type[:, 1:]), torch.zeros_like(sc.region_valid)], 1
    )
    try:
        traffic = TrafficMode(traffic)
    except ValueError:
        known = ", ".join(m.value for m in TrafficMode)
        raise InputError(f"sim.reset: unknown traffic mode {traffic!r}; known: {known}") from None
    if isinstance(reactive, bool):
        reactive = reactive or traffic is TrafficMode.IDM
        reactive_mask = torch.full((B, N), reactive, dtype=torch.bool, device=dev)
    else:
        reactive_mask = reactive.to(dev).bool().clone()
    reactive_mask[:, 0] = False
    log_idm = ~reactive_mask & (traffic is TrafficMode.REPLAY_IDM)
    log_idm[:, 0] = False
    reactive_mask = reactive_mask & valid
    path_s = log_path(sc.agent_xy, sc.agent_valid)
    # desired speed: the speed at t_now, capped by the lane's limit (IDMVehicle.acceleration)
    limit = L.gather_lane(sc.lane_speed_limit, lanes_all)
    speed0 = state[..., 3].clamp(min=0)
    speed0 = torch.where(limit > 0, torch.minimum(speed0, limit), speed0)
    meta = ts = None
    if config.action_kind is ActionKind.META:
        ts = torch.tensor(config.target_speeds, dtype=sc.dtype, device=dev)
        meta = C.init_meta_state(state[:, :1, 3], ego_lane[:, None], ts)
    box_table = torch.cat([torch.cat([state[..., :3], sc.agent_size], -1), sc.region_box], 1)
    static_table = torch.cat([sc.agent_type == int(AgentType.STATIC), sc.region_valid | True], 1)
    valid_table = torch.cat([valid, sc.region_valid], 1)
    zeros = torch.zeros(B, dtype=torch.long, device=dev)
    region_coords = L.project_points(geom, sc.region_box[..., :2].to(state.dtype))
    return SimState(
        scenario=sc,
        geometry=geom,
        config=config,
        horizon=H,
        step=zeros,
        common_step=0,
        agent_state=state,
        agent_valid=valid,
        ego_lane=ego_lane,
        n_side=n_side,
        reactive=reactive_mask,
        any_reactive=bool(reactive_mask.any()),
        reactive_lane=lanes_all,
        reactive_target=lanes_all.clone(),
        reactive_speed=speed0,
        log_idm=log_idm,
        any_log_idm=bool(log_idm.any()),
        any_open_end=bool(sc.lane_open.any()),
        log_path_s=path_s,
        log_s=path_s[:, :, sc.t_now],
        meta=meta,
        meta_speeds=ts if meta is not None else None,
        collided=torch.zeros(B, dtype=torch.bool, device=dev),
        first_collision=torch.full((B,), -1, dtype=torch.long, device=dev),
        collided_with=zeros.clone(),
        went_offroad=torch.zeros(B, dtype=torch.bool, device=dev),
        hit_av=torch.zeros_like(state[:, 0]),
        hit_box=torch.zeros_like(box_table[:, 0]),
        hit_static=torch.zeros(B, dtype=torch.bool, device=dev),
        hit_lane=zeros.clone(),
        logged_state=logged_state,
        logged_valid=logged_valid,
        is_vehicle=is_vehicle,
        static_table=static_table,
        box_table=box_table,
        valid_table=valid_table,
        region_coords=region_coords,
        lane_coords=L.project_points(geom, state[..., :2]).cat(region_coords),
        hit_s=torch.zeros_like(state[:, 0, 0]),
    )


def _put_rows(old, rows: torch.Tensor, new, dim: int = 0):
    """``old`` with ``old[rows] = new`` along ``dim`` (a copy; tensors, or dataclasses of them)."""
    if old is None:
        return None
    if dataclasses.is_dataclass(old):
        return type(old)(
            **{
                f.name: _put_rows(getattr(old, f.name), rows, getattr(new, f.name), dim)
                for f in dataclasses.fields(old)
            }
        )
    if not isinstance(old, torch.Tensor):
        return old
    return old.index_copy(dim, rows, new)


def reset_where(
    state: SimState,
    mask: torch.Tensor,
    scenario: Scenario,
    *,
    traffic: TrafficMode | str = TrafficMode.REPLAY,
    reactive: bool | torch.Tensor = False,
) -> SimState:
    """Restart the scenarios where ``mask [B]`` is True from the same rows of ``scenario``;
    the other rows of ``state`` are left exactly as they were.

    ``scenario``: a batch of B scenarios shaped like ``state.scenario`` (same N, T, L, P, S, R,
    t_now, dt); only its rows under ``mask`` are read. ``traffic``, ``reactive``: as in
    :func:`reset`, for the
    new rows (a Bool[B, N] mask is read at the same rows).
    """
    mask = mask.to(state.step.device).bool()
    if mask.shape != (state.batch_size,):
        raise InputError(
            f"sim.reset_where: mask must be [{state.batch_size}], got {tuple(mask.shape)}"
        )
    old = state.scenario
    same = (
        scenario.batch_size == old.batch_size
        and scenario.t_now == old.t_now
        and scenario.dt == old.dt
        and all(getattr(scenario, k).shape == getattr(old, k).shape for k in scenario.tensors())
    )
    if not same:
        raise InputError(
            "sim.reset_where: the scenario must have the state's batch size, shapes, t_now and dt"
        )
    rows = mask.nonzero()[:, 0]
    if rows.numel() == 0:
        return state
    sub = scenario.index(rows)
    sub_reactive = reactive if isinstance(reactive, bool) else reactive.to(rows.device)[rows]
    fresh = reset(sub, state.config, traffic=traffic, reactive=sub_reactive, horizon=state.horizon)
    ids = list(old.scenario_id) if old.scenario_id else []
    if scenario.scenario_id:
        ids = ids or [""] * old.batch_size
        for r in rows.tolist():
            ids[r] = scenario.scenario_id[r]
    merged = old.replace(
        **{k: getattr(old, k).index_copy(0, rows, getattr(sub, k)) for k in old.tensors()},
        scenario_id=tuple(ids),
    )
    changes = {
        "scenario": merged,
        "box_table": state.box_table.index_copy(0, rows, fresh.box_table),
        "valid_table": state.valid_table.index_copy(0, rows, fresh.valid_table),
    }
    for f in dataclasses.fields(SimState):
        name = f.name
        if name in changes or name in (
            "config",
            "horizon",
            "any_reactive",
            "any_log_idm",
            "any_open_end",
            "common_step",
            "meta_speeds",  # the meta-actions' target speeds: one table for every row
        ):
            continue
        dim = 1 if name in ("logged_state", "logged_valid") else 0
        changes[name] = _put_rows(getattr(state, name), rows, getattr(fresh, name), dim)
    changes["any_reactive"] = bool(changes["reactive"].any())
    changes["any_log_idm"] = bool(changes["log_idm"].any())
    changes["any_open_end"] = bool(changes["scenario"].lane_open.any())
    changes["common_step"] = 0 if rows.numel() == state.batch_size else None
    changes["decides"] = None
    changes["geometry"].uniform  # noqa: B018 - its host sync here, at reset, not in a step
    return dataclasses.replace(state, **changes)


def observe(state: SimState) -> Observation:
    """The planner's view of the current step (its ``Kinematics`` table is computed lazily)."""
    sc, geom = state.scenario, state.geometry
    agents, valid, ego_lane = state.agent_state, state.agent_valid, state.ego_lane

    def kinematics():
        region = sc.region_box
        region_state = torch.cat([region[..., :3], torch.zeros_like(region[..., :1])], -1)
        others = torch.cat([agents[:, 1:], region_state], 1)
        others_valid = torch.cat([valid[:, 1:], sc.region_valid], 1)
        return kinematics_observation(
            geom,
            agents[:, 0],
            ego_lane,
            state.n_side,
            others,
            others_valid,
            state.config.obs_config,
            state.is_vehicle,
            state.lane_coords,
        )

    return Observation(
        agents[:, 0],
        agents,
        valid,
        ego_lane,
        state.step,
        sc,
        geom,
        kinematics,
        state.common_step,
        state.lane_coords,
        state.decides,
    )


def _reactive_step(state: SimState, next_state, next_valid):
    """IDM/MOBIL drivers: their next states (where reactive) and lane bookkeeping."""
    sc, geom, p = state.scenario, state.geometry, state.config.idm_params
    agents, valid, mask = state.agent_state, state.agent_valid, state.reactive
    B, N = mask.shape
    index = torch.arange(N, device=mask.device).expand(B, N)
    view = idm.with_obstacles(  # regions are obstacles for IDM and MOBIL, as in highway-env
        idm.TrafficView(
            agents[..., :2],
            agents[..., 2],
            agents[..., 3],
            valid,
            torch.where(mask, state.reactive_speed, agents[..., 3]),
        ),
        sc.region_box,
        sc.region_valid,
    )
    coords = state.lane_coords
    target = C.follow_road(
        geom,
        sc.lane_succ,
        state.reactive_target,
        agents[..., :2],
        s=coords.at(state.reactive_target, index)[0],
    )
    decide, may_decide = idm.decision_steps(
        state.step, state.common_step, idm.decision_period(sc.dt), state.decides
    )
    if may_decide:  # a mask on the step counter; skipped only where the host knows none decides
        target = idm.mobil_decision(
            geom,
            sc.lane_left,
            sc.lane_right,
            state.reactive_lane,
            target,
            index,
            view,
            p,
            mask & decide[:, None],
            coords,
        )
    acc = idm.idm_step(geom, state.reactive_lane, target, index, view, p, coords)
    steer = C.steering_control(geom, target, agents, coords=coords.at(target, index))
    moved = bicycle_step(agents, acc, steer, sc.dt)
    next_state = torch.where(mask[..., None], moved, next_state)
    next_valid = next_valid | mask
    return next_state, next_valid, target


def _track_reactive(state: SimState, target: torch.Tensor, coords: L.LaneCoords) -> torch.Tensor:
    """The lane of every agent after the step (its lane, target, neighbours or successors
    nearest to it), from the step's new ``coords``. Shape: [B, N]."""
    sc = state.scenario
    B, N = state.reactive.shape
    index = torch.arange(N, device=target.device).expand(B, N)
    cand = L.lane_candidates(state.reactive_lane, target, sc.lane_left, sc.lane_right, sc.lane_succ)
    return L.track_lane(state.geometry, state.reactive_lane, cand, None, coords, index)


def _off_log(state: SimState) -> torch.Tensor:
    """Agents that do not follow their log: the AV and IDM/MOBIL drivers. Shape: [B, N]."""
    av = torch.ones_like(state.reactive[:, :1])
    return torch.cat([av, state.reactive[:, 1:]], 1)


def step(state: SimState, action: torch.Tensor) -> tuple[SimState, StepInfo]:
    """Advance every scenario by one ``dt``: the AV by ``action``, the others by replay or IDM.

    ``action``: [B, 2] (accel [m/s^2], steer [rad]) for ``ActionKind.CONTINUOUS``, clipped to
    +-``MAX_ACCEL`` and +-``MAX_STEER`` (:mod:`marl_edit.sim.bicycle`; the rows
    that needed it: ``StepInfo.clipped``), or [B] meta action indices for ``ActionKind.META``.
    A collided AV stays where it is.
    """
    sc, geom = state.scenario, state.geometry
    B, N = state.agent_valid.shape
    agents = state.agent_state
    meta = state.meta
    if state.config.action_kind is ActionKind.META:
        ts = state.meta_speeds
        meta, acc, steer = C.meta_action_control(
            geom,
            sc.lane_left,
            sc.lane_right,
            sc.lane_succ,
            meta,
            action.view(B, 1).long(),
            agents[:, :1],
            ts,
            coords=state.lane_coords,
            index=torch.zeros_like(meta.target_lane),
        )
        applied = torch.stack([acc[:, 0], steer[:, 0]], -1)
        clipped = torch.zeros_like(state.collided)
    else:
        raw = action.to(sc.dtype).view(B, 2)
        acc, steer, clipped = clip_action(raw[:, 0], raw[:, 1])
        applied = torch.stack([acc, steer], -1)
        clipped = clipped & ~state.collided
    ego_next = bicycle_step(agents[:, 0], applied[:, 0], applied[:, 1], sc.dt)
    ego_next = torch.where(state.collided[:, None], agents[:, 0], ego_next)

    next_state, next_valid = _logged_at(state, sc.t_now + state.step + 1)
    r_lane, r_target = state.reactive_lane, state.reactive_target
    if state.any_reactive:
        next_state, next_valid, r_target = _reactive_step(state, next_state, next_valid)
    log_s = state.log_s
    if state.any_log_idm:
        moved, moved_s = replay_idm_step(
            sc.agent_xy,
            sc.agent_yaw,
            state.log_path_s,
            sc.t_now + state.step + 1,
            next_state,
            next_valid,
            agents,
            state.agent_valid,
            sc.agent_size,
            state.log_s,
            sc.dt,
            state.config.idm_params,
            off_log=_off_log(state),
            obstacles=(sc.region_box, sc.region_valid),
        )
        m = state.log_idm
        next_state = torch.where(m[..., None], moved, next_state)
        log_s = torch.where(m, moved_s, log_s)
    next_state = torch.cat([ego_next[:, None], next_state[:, 1:]], 1)
    next_valid = torch.cat([torch.ones_like(next_valid[:, :1]), next_valid[:, 1:]], 1)
    # The step's one projection of every agent onto every lane, read from here on.
    coords = L.project_points(geom, next_state[..., :2]).cat(state.region_coords)
    if state.any_reactive:
        r_lane = _track_reactive(state, r_target, coords)

    # Safety checks of the AV after the step: one [B, N + R] box table, built anew.
    box = torch.cat([torch.cat([next_state[..., :3], sc.agent_size], -1), sc.region_box], 1)
    valid_all = torch.cat([next_valid, sc.region_valid], 1)
    overlap = overlap_with(box[:, :1], box[:, 1:], valid_all[:, 1:])[:, 0]
    collision = overlap.any(-1)
    new = collision & ~state.collided
    off = L.boxes_off_road(geom, box[:, :1], state.config.offroad_margin)[:, 0]
    hit_index = overlap.long().argmax(-1)
    hit_row = hit_index[:, None, None].expand(B, 1, 5)
    code = torch.where(hit_index < N - 1, hit_index + 1, -(1 + hit_index - (N - 1)))
    cand = L.lane_candidates(
        state.ego_lane[:, None], state.ego_lane[:, None], sc.lane_left, sc.lane_right, sc.lane_succ
    )
    zero = torch.zeros_like(state.ego_lane[:, None])
    ego_lane = L.track_lane(geom, state.ego_lane[:, None], cand, None, coords, zero)[:, 0]
    # Beyond an open end of the map, a box outside the drivable area is off the map, not off road.
    if state.any_open_end:
        past = L.beyond_open_end(sc.lane_xy, sc.lane_valid, sc.lane_open, ego_lane, ego_next[:, :2])
        off_map = off & past
        off = off & ~past
    else:  # closed maps (every highway-env world): nothing is beyond the map
        off_map = torch.zeros_like(off)
    nxt = dataclasses.replace(
        state,
        step=state.step + 1,
        common_step=None if state.common_step is None else state.common_step + 1,
        decides=None,  # the compiled stepper's hint holds for one step
        agent_state=next_state,
        agent_valid=next_valid,
        ego_lane=ego_lane,
        reactive_lane=r_lane,
        reactive_target=r_target,
        meta=meta,
        collided=state.collided | collision,
        first_collision=torch.where(new, state.step, state.first_collision),
        collided_with=torch.where(new, code, state.collided_with),
        went_offroad=state.went_offroad | off,
        log_s=log_s,
        hit_av=torch.where(new[:, None], ego_next, state.hit_av),
        hit_box=torch.where(new[:, None], box[:, 1:].gather(1, hit_row).squeeze(1), state.hit_box),
        hit_static=torch.where(
            new, state.static_table[:, 1:].gather(1, hit_row[..., 0])[:, 0], state.hit_static
        ),
        hit_lane=torch.where(new, ego_lane, state.hit_lane),
        box_table=box,
        valid_table=valid_all,
        lane_coords=coords,
        hit_s=torch.where(new, coords.at(ego_lane[:, None], zero)[0][:, 0], state.hit_s),
    )
    return nxt, StepInfo(applied, collision, new, off, off_map, clipped)


def contacts(state: SimState) -> tuple[torch.Tensor, torch.Tensor]:
    """Contact type (:class:`~marl_edit.sim.contact.Contact`) and fault of every scenario's first
    collision (NONE / False where the AV has not collided). Shapes: [B] (long), [B] (bool)."""
    lane = state.hit_lane[:, None]
    heading = L.heading_at(state.geometry, lane, state.hit_s[:, None])[:, 0]
    size = state.scenario.agent_size[:, 0]
    return classify(state.hit_av, size, state.hit_box, state.hit_static, heading, state.collided)
