"""The one driving core: B closed-loop drives of the AV, one decision at a time, batched over
the rows. :class:`~marl_edit.env.planner_vec_env.PlannerVecEnv` (B drives over buffer draws)
and the planner's turn of :class:`~marl_edit.env.aec.EditPlannerAEC` (B = 1) are views of it.

    rules = DriveRules(decision_period=10, end_on_offroad=True)
    state = engine.reset(scenarios, engine.SimConfig(ActionKind.META), horizon=400)
    length = torch.zeros(B, dtype=torch.long)
    d = decide(state, action, length, rules)        # d.reward, d.done, d.time_out [B]
    state, length = d.state, torch.where(d.done, 0, d.length)   # after the view's resets

One decision (:func:`decide`) is ``decision_period`` 0.1 s steps of
:func:`marl_edit.sim.engine.step`: a meta-action is applied at the first of them and IDLE at the
others, as highway-env applies one meta-action per policy step (``decision_period`` 10 = its
default ``policy_frequency`` of 1 Hz); a continuous action (acceleration [m/s^2], steering
[rad]), clipped to highway-env's ``ContinuousAction`` ranges (:data:`MAX_ACCEL`,
:data:`MAX_STEER`), is held.

Reward per step, highway-env's ``HighwayEnv._rewards`` without the right-lane term
(:class:`DriveReward`, :func:`drive_reward`):

    r = on_road * lmap(c * crashed + h * clip((v_fwd - v_lo) / (v_hi - v_lo), 0, 1),
                       [c, h], [0, 1])

with c = -1, h = 0.4, [v_lo, v_hi] = [20, 30] m/s, v_fwd = v cos(yaw - lane heading)
(:func:`forward_speed`; highway-env: v cos(heading) on its x-aligned roads) and ``lmap`` only
when ``normalize``. The reward of a decision is the mean of its steps' rewards; a drive that
ends inside the period: the sum of its steps' rewards up to its end, divided by the period (the
later steps of the period do not count).

Ends of a drive (a row ends at most once per decision; the view restarts it):

- a collision of the AV (a terminal state);
- the AV off the drivable area after a step, with ``end_on_offroad`` (a terminal state);
- ``state.horizon`` steps driven (the drive's ``length``): a time-out, where no terminal state
  is reached at that step (the drive is cut, not ended: PPO bootstraps it with gamma * V(s)).

:class:`DriveTraces` keeps the per-step records of B drives and turns a row's drive into a
:class:`~marl_edit.sim.rollout.Rollout` (:func:`~marl_edit.sim.rollout.stack_rollout`).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from marl_edit.geometry import lanes as L
from marl_edit.sim import engine
from marl_edit.sim.controllers import MetaAction
from marl_edit.sim.planner import ActionKind
from marl_edit.sim.rollout import Rollout, stack_rollout

NUM_META = len(MetaAction)
"""highway-env's DiscreteMetaAction: LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER."""
MAX_ACCEL = 5.0
"""highway-env ``ContinuousAction.ACCELERATION_RANGE`` = (-5, 5) [m/s^2]."""
MAX_STEER = float(np.pi / 4)
"""highway-env ``ContinuousAction.STEERING_RANGE`` = (-pi/4, pi/4) [rad]."""
DRIVE_TERMS = ("collision", "high_speed", "on_road")
"""The planner's per-step terms (:class:`DriveReward`)."""


# ---------------------------------------------------------------------------------- reward
@dataclasses.dataclass(frozen=True)
class DriveReward:
    """The planner's per-step reward: highway-env ``HighwayEnv`` defaults, right lane left out
    (module docstring for the equation)."""

    collision: float = -1.0
    """highway-env ``collision_reward``: weight of ``crashed`` (the AV overlaps a box)."""
    high_speed: float = 0.4
    """highway-env ``high_speed_reward``: weight of the forward speed mapped on ``speed_range``."""
    speed_range: tuple[float, float] = (20.0, 30.0)
    """highway-env ``reward_speed_range`` [m/s]."""
    normalize: bool = True
    """highway-env ``normalize_reward``: map [collision, high_speed] onto [0, 1]."""

    def __post_init__(self):
        lo, hi = self.speed_range
        if not hi > lo:
            raise ValueError(f"DriveReward.speed_range must rise, got {self.speed_range}")
        if self.normalize and not self.high_speed > self.collision:
            raise ValueError("DriveReward: normalize needs high_speed > collision")


def drive_reward(
    crashed: torch.Tensor, forward_speed: torch.Tensor, on_road: torch.Tensor, cfg: DriveReward
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """(reward [B], terms [B] each) of one step (module docstring). crashed, on_road: bool [B];
    forward_speed [m/s] [B]."""
    lo, hi = cfg.speed_range
    speed = ((forward_speed - lo) / (hi - lo)).clamp(0.0, 1.0)
    terms = {
        "collision": cfg.collision * crashed.float(),
        "high_speed": cfg.high_speed * speed.float(),
        "on_road": on_road.float(),
    }
    r = terms["collision"] + terms["high_speed"]
    if cfg.normalize:  # highway-env utils.lmap(r, [c, h], [0, 1])
        r = (r - cfg.collision) / (cfg.high_speed - cfg.collision)
    return r * terms["on_road"], terms


def forward_speed(state: engine.SimState) -> torch.Tensor:
    """v cos(yaw - lane heading) of the AV on its current lane [m/s]. Shape: [B]."""
    ego = state.agent_state[:, 0]
    lane = state.ego_lane[:, None]
    s, _ = state.lane_coords.at(lane, torch.zeros_like(lane))  # the step's projection
    heading = L.heading_at(state.geometry, lane, s)[:, 0]
    return ego[:, 3] * torch.cos(ego[:, 2] - heading)


def clip_action(action: torch.Tensor) -> torch.Tensor:
    """(accel, steer) [B, 2] clipped to highway-env's ``ContinuousAction`` ranges, in the
    action's dtype: accel in [-MAX_ACCEL, MAX_ACCEL] [m/s^2], steer in [-MAX_STEER, MAX_STEER]
    [rad] (the bounds as float32, the action space's ``Box``)."""
    high = torch.tensor([MAX_ACCEL, MAX_STEER], dtype=torch.float32, device=action.device)
    return torch.minimum(torch.maximum(action, -high), high)


# ---------------------------------------------------------------------------------- rules
@dataclasses.dataclass(frozen=True)
class DriveRules:
    """How a drive is decided, paid and ended (module docstring)."""

    decision_period: int = 1
    """0.1 s steps per decision: a meta-action at the first, IDLE at the others; a continuous
    action held."""
    end_on_offroad: bool = False
    """Leaving the drivable area ends the drive (a terminal state)."""
    reward: DriveReward = DriveReward()

    def __post_init__(self):
        p = self.decision_period
        if isinstance(p, bool) or not isinstance(p, int) or p < 1:
            raise ValueError(f"DriveRules.decision_period must be an int >= 1, got {p!r}")
        if not isinstance(self.end_on_offroad, bool):
            raise ValueError(
                f"DriveRules.end_on_offroad must be a bool, got {self.end_on_offroad!r}"
            )
        if not isinstance(self.reward, DriveReward):
            raise ValueError(f"DriveRules.reward must be a DriveReward, got {self.reward!r}")


@dataclasses.dataclass(frozen=True)
class Decision:
    """One decision of B drives (:func:`decide`). Shapes [B]."""

    state: engine.SimState
    """The engine state after the period's last step. A row that ended inside the period has
    been stepped on to the period's end (its view restarts it)."""
    length: torch.Tensor
    """Steps of each drive (long): at its end where it ended."""
    reward: torch.Tensor
    """The decision's reward (float64, module docstring)."""
    terms: dict[str, torch.Tensor]
    """Each term of :data:`DRIVE_TERMS`, summed and divided as the reward is (float64)."""
    done: torch.Tensor
    """The drive ended in this decision (terminal or time-out)."""
    time_out: torch.Tensor
    """... by the horizon, with no terminal state at that step."""
    collision: torch.Tensor
    """The AV overlapped a box after a step of its drive in this decision."""
    offroad: torch.Tensor
    """The AV was off the drivable area after a step of its drive in this decision."""
    log: dict[str, torch.Tensor] | None
    """The decision's log scalars (:func:`step_log`, merged over the period by
    :func:`merge_logs`); None unless asked for."""


def decide(
    state: engine.SimState,
    action: torch.Tensor,
    length: torch.Tensor,
    rules: DriveRules,
    *,
    traces: DriveTraces | None = None,
    log: bool = False,
) -> Decision:
    """One decision of every drive of ``state``: ``rules.decision_period`` engine steps.

    ``action``: [B, 2] (accel [m/s^2], steer [rad]; clipped, held for the period) for a
    CONTINUOUS engine, [B] long meta-action indices for a META one (applied at the first step,
    IDLE at the others). ``length``: [B] steps driven so far; a drive times out at
    ``state.horizon``. ``traces``: appended at every step. ``log``: compute
    :attr:`Decision.log`. Run it in one grad mode for a state's whole life (the engine
    refreshes scratch tables in place).
    """
    if state.config.action_kind is ActionKind.META:
        hold = torch.full_like(action, int(MetaAction.IDLE))
    else:
        action = hold = clip_action(action)
    B, dev = state.batch_size, state.step.device
    ended = torch.zeros(B, dtype=torch.bool, device=dev)
    time_outs, collision, offroad = (torch.zeros_like(ended) for _ in range(3))
    total = torch.zeros(B, dtype=torch.float64, device=dev)
    logs, counts = [], []
    for k in range(rules.decision_period):
        state, info = engine.step(state, action if k == 0 else hold)
        r, terms = drive_reward(info.collision, forward_speed(state), ~info.offroad, rules.reward)
        live = ~ended
        total = total + torch.where(live, r.to(torch.float64), 0.0)
        if k == 0:  # every drive is live at the first step (a term's -0.0 is kept)
            sums = {n: terms[n].to(torch.float64) for n in DRIVE_TERMS}
        else:
            sums = {
                n: x + torch.where(live, terms[n].to(torch.float64), 0.0) for n, x in sums.items()
            }
        collision = collision | (live & info.collision)
        offroad = offroad | (live & info.offroad)
        length = torch.where(live, length + 1, length)
        terminal = state.collided
        if rules.end_on_offroad:
            terminal = terminal | info.offroad
        time_out = (length >= state.horizon) & ~terminal
        done = (terminal | time_out) & live
        if log:
            logs.append(step_log(state, r, terms, done, time_out, length))
            counts.append(done.sum())
        if traces is not None:
            traces.append(state, info, done)
        time_outs = time_outs | (time_out & done)
        ended = ended | done
    period = rules.decision_period
    if period > 1:
        total = total / period
        sums = {n: s / period for n, s in sums.items()}
    merged = None
    if log:
        merged = logs[0] if period == 1 else merge_logs(logs, counts)
    return Decision(state, length, total, sums, ended, time_outs, collision, offroad, merged)


# ---------------------------------------------------------------------------------- logs
def step_log(state, r, terms, done, time_out, length) -> dict[str, torch.Tensor]:
    """The log scalars (0-dim float32) of one step, before any restart: ``reward/<term>``
    (:data:`DRIVE_TERMS`) and ``reward/total``, means over all B rows; ``drive/speed``, the mean
    AV speed [m/s]; over the rows that ended at this step (absent when none did):
    ``episode/collision``, ``episode/collision_at_fault`` (:func:`marl_edit.sim.engine.contacts`),
    ``episode/offroad`` (left the road at some step of the drive), ``episode/time_out`` and
    ``episode/length`` (steps)."""
    log = {f"reward/{k}": terms[k].to(torch.float32).mean() for k in DRIVE_TERMS}
    log["reward/total"] = r.to(torch.float32).mean()
    log["drive/speed"] = state.agent_state[:, 0, 3].to(torch.float32).mean()
    rows = done.nonzero()[:, 0]
    if rows.numel():
        _, at_fault = engine.contacts(state)

        def rate(x: torch.Tensor) -> torch.Tensor:
            return x[rows].to(torch.float32).mean()

        log["episode/collision"] = rate(state.collided)
        log["episode/collision_at_fault"] = rate(state.collided & at_fault)
        log["episode/offroad"] = rate(state.went_offroad)
        log["episode/time_out"] = rate(time_out)
        log["episode/length"] = rate(length)
    return log


def merge_logs(logs: list[dict], counts: list[torch.Tensor]) -> dict[str, torch.Tensor]:
    """The log of one decision from those of its steps: per-step means averaged over the
    steps; ``episode/...`` rates weighted by the drives that ended at each step (``counts``;
    absent when none did)."""
    out = {}
    for key in dict.fromkeys(k for log in logs for k in log):
        if key.startswith("episode/"):
            w = [(log[key], c) for log, c in zip(logs, counts, strict=True) if key in log]
            n = sum(c for _, c in w)
            out[key] = (sum(v * c for v, c in w) / n).to(torch.float32)
        else:
            out[key] = torch.stack([log[key] for log in logs]).mean()
    return out


# ---------------------------------------------------------------------------------- traces
class DriveTraces:
    """The per-step records of B drives, so that a row's drive can be handed on as a B = 1
    :class:`~marl_edit.sim.rollout.Rollout`: each step appends the [B, ...] tensors once; a
    row's drive is its start state plus its steps since then. Only the steps of running drives
    are kept (at most the horizon).

    ``keep_ended``: the Rollouts of the drives that end (:meth:`append` with ``done``) are
    built at their last step and kept in :attr:`ended` until the owner takes them."""

    def __init__(self, state: engine.SimState, *, keep_ended: bool = False):
        self.steps: list[tuple[torch.Tensor, torch.Tensor, engine.StepInfo]] = []
        """(agent_state, agent_valid, StepInfo) of each step kept."""
        self.offset = 0
        """Absolute index of ``steps[0]``."""
        self.begin = torch.zeros(state.batch_size, dtype=torch.long)
        """Absolute step index at which each row's drive began (CPU)."""
        self.start = state.agent_state.clone()
        """Each row's state at the start of its drive. Shape: [B, N, 4]."""
        self.start_valid = state.agent_valid.clone()
        self.ended: list[tuple[int, Rollout]] | None = [] if keep_ended else None
        """(row, drive) of the drives ended since the owner last emptied it, in the order they
        ended (by step, then row); None without ``keep_ended``."""

    def append(
        self, state: engine.SimState, info: engine.StepInfo, done: torch.Tensor | None = None
    ) -> None:
        """After ``engine.step`` (before any restart): this step's states and flags; ``done``
        [B]: the rows whose drives ended at this step (kept in :attr:`ended`)."""
        self.steps.append((state.agent_state, state.agent_valid, info))
        if self.ended is None or done is None:
            return
        rows = done.nonzero()[:, 0].tolist()
        if rows:
            contacts = engine.contacts(state)
            self.ended.extend((b, self.rollout(b, state, contacts)) for b in rows)

    def rollout(
        self,
        b: int,
        state: engine.SimState,
        contacts: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> Rollout:
        """Row ``b``'s drive up to the last step as a B = 1 Rollout (``state``: the engine
        state after that step, before a restart; ``contacts``: ``engine.contacts(state)``
        where already computed)."""
        steps = self.steps[int(self.begin[b]) - self.offset :]
        return stack_rollout(
            [self.start, *(s[0] for s in steps)],
            [self.start_valid, *(s[1] for s in steps)],
            [s[2] for s in steps],
            state,
            rows=slice(b, b + 1),
            contacts=contacts,
        )

    def restarted(self, mask: torch.Tensor, state: engine.SimState) -> None:
        """The rows under ``mask`` [B] started new drives (``state`` after the restart): their
        drives begin at the next step; steps no running drive needs are dropped."""
        now = self.offset + len(self.steps)
        self.begin = torch.where(mask.cpu(), now, self.begin)
        self.start = torch.where(mask[:, None, None], state.agent_state, self.start)
        self.start_valid = torch.where(mask[:, None], state.agent_valid, self.start_valid)
        first = int(self.begin.min())
        if first > self.offset:
            del self.steps[: first - self.offset]
            self.offset = first
