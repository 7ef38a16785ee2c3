"""``il``: a behaviour-cloning planner (ChauffeurNet-style) that drives closed loop.

Model (:class:`ILModel`): the VectorNet encoder of the forecasting pretraining
(``marl_edit/assets/vectornet_forecast.pt``, fine-tuned) reads the scene as AV-centric
polylines (history only: the last ``history`` steps up to now, the lanes, the regions); an MLP on
the AV polyline's embedding predicts H future waypoints of the AV in its own frame at now
(x forward, y to the driver's right), as offsets from the current-speed extrapolation::

    w_h = (v_0 (h + 1) dt, 0) + MLP(e_AV)_h        h = 0..H-1, [m]

(the extrapolation uses only the current speed, not past motion: the past-motion dropout of the
training, :mod:`marl_edit.jobs.pretrain_planner_il`, may hide the AV's history).

Closed loop (:class:`ILPlanner`): the planner keeps its own history buffer of the *simulated*
agent states (the encoder never sees the log's past once the drive has begun; at reset the
buffer holds the logged past up to now), replans every ``replan_every`` steps (batched over
the rows due, :meth:`~marl_edit.sim.planner.Observation.steps_where`) and between replans
tracks the last plan, kept in world coordinates with its origin (the pose it was planned from)
prepended: ``P_0 = p(t_plan)``, ``P_i = w_{i-1}``. At e = t - t_plan steps after the plan:

- speed: v* = ||P_{e+1} - P_e|| / dt, e_lon = (P_e - p) . u(psi_ref),
  v_ref = max(0, v* + e_lon / tau), a = clip((v_ref - v) / tau_v, -max_brake, max_accel);
- heading: pure pursuit to P_{e+L} (L = ``lookahead`` steps), psi_ref = atan2(P_{e+L} - p)
  where it is farther than ``min_lookahead`` m (else the current heading); the yaw rate
  r = wrap(psi_ref - psi) / tau_psi becomes highway-env's bicycle slip sin(beta) = r l / v
  and the steer delta = atan(2 tan beta), as :mod:`marl_edit.planners.log_following` does.

Reference trajectory for the metric ``l2_to_il`` (:mod:`marl_edit.metrics.il_distance`):
:func:`reference_trajectory` is the model's open-loop plan from each scenario's start.
:func:`agent_l2_to_il` takes the same plan for any other road user (:func:`as_av` swaps it
into the AV's slot): ``marl-edit eval``'s plausibility L2 of the edited agents.

Weights file (:func:`save_weights` / :func:`load_weights`, plain data for
``torch.load(weights_only=True)``)::

    {"format": "marl_edit.planner_il", "version": 1, "config": to_dict(ILConfig),
     "state_dict": {name: tensor}, "meta": {...}}
"""

from __future__ import annotations

import dataclasses
import math
import os
from pathlib import Path

import torch
from torch import nn

from marl_edit.config import ConfigError, build, to_dict
from marl_edit.config.fields import check_int, check_number
from marl_edit.errors import MarlEditError
from marl_edit.files import (
    FileFormatError,
    atomic_torch_save,
    check_finite_tensors,
    check_header,
    check_state_dict,
    load_torch,
)
from marl_edit.geometry import lanes as L
from marl_edit.geometry import to_local, to_world
from marl_edit.geometry.angles import wrap_angle
from marl_edit.models.polylines import SCENE_KEYS
from marl_edit.models.vectornet import VectorNet, VectorNetConfig
from marl_edit.scenario import Scenario
from marl_edit.sim.bicycle import HALF_LENGTH, MAX_STEER, steer_for_slip
from marl_edit.sim.planner import ActionKind, Observation

WEIGHTS_FORMAT = "marl_edit.planner_il"
WEIGHTS_VERSION = 1
SHIPPED_WEIGHTS = Path(__file__).resolve().parents[1] / "assets" / "planner_il.pt"
"""The weights the package ships (``marl-edit pretrain planner-il --install``)."""
MIN_SPEED = 1.0
"""Speed below which the slip is computed as if at this speed [m/s]."""
_STATIC_KEYS = tuple(k for k in SCENE_KEYS if not k.startswith("agent_")) + (
    "agent_size",
    "agent_type",
)


class ILWeightsError(MarlEditError):
    """An IL planner weights file is missing, unreadable or malformed; names the file."""


@dataclasses.dataclass(frozen=True)
class ILConfig:
    """The imitation model and its closed-loop tracker."""

    horizon: int = 30
    """H: future waypoints predicted, one per step (30 at dt = 0.1 s: 3 s)."""
    history: int = 11
    """Steps of agent history the encoder sees, now included (11: 1 s)."""
    hidden: int = 128
    """Hidden width of the waypoint head."""
    dt: float = 0.1
    """Step length [s]."""
    replan_every: int = 5
    """Closed loop: steps between replans (5 = 0.5 s)."""
    lookahead: int = 8
    """Closed loop: pure-pursuit lookahead along the plan [steps]."""
    min_lookahead: float = 1.0
    """Closed loop: a lookahead point nearer than this keeps the heading [m]."""
    tau: float = 0.5
    """Closed loop: time constant of the along-track position correction [s]."""
    tau_speed: float = 0.3
    """Closed loop: time constant of the speed tracking [s]."""
    tau_heading: float = 0.3
    """Closed loop: time constant of the heading tracking [s]."""
    max_accel: float = 4.0
    """[m/s^2]."""
    max_brake: float = 8.0
    """[m/s^2]."""

    def __post_init__(self):
        check_int("ILConfig.horizon", self.horizon, 1)
        check_int("ILConfig.history", self.history, 1)
        check_int("ILConfig.hidden", self.hidden, 1)
        check_int("ILConfig.replan_every", self.replan_every, 1)
        check_int("ILConfig.lookahead", self.lookahead, 1)
        for name in ("dt", "tau", "tau_speed", "tau_heading", "max_accel", "max_brake"):
            check_number(f"ILConfig.{name}", getattr(self, name), low=0.0)
        check_number("ILConfig.min_lookahead", self.min_lookahead, low=0.0, strict=False)
        if self.replan_every + self.lookahead > self.horizon:
            raise ConfigError(
                f"ILConfig.replan_every + lookahead ({self.replan_every} + {self.lookahead}) "
                f"must be <= horizon ({self.horizon})"
            )


# ----------------------------------------------------------------------------- observations
def scene_obs(
    sc: Scenario,
    xy: torch.Tensor,
    yaw: torch.Tensor,
    speed: torch.Tensor,
    valid: torch.Tensor,
) -> dict[str, torch.Tensor]:
    """The encoder's input: the static context of ``sc`` and an agent history ending now.

    xy [B, N, Th, 2], yaw / speed / valid [B, N, Th]; the last step is now (``t_now = Th - 1``).
    """
    obs = {k: getattr(sc, k) for k in _STATIC_KEYS}
    obs.update(agent_xy=xy, agent_yaw=yaw, agent_speed=speed, agent_valid=valid.bool())
    obs["t_now"] = torch.full((xy.shape[0],), xy.shape[2] - 1, dtype=torch.long, device=xy.device)
    return obs


def logged_history(sc: Scenario, history: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The logged agent states of the ``history`` steps up to ``sc.t_now`` (steps before the
    window invalid): (state [B, N, history, 4] (x, y, yaw, speed), valid [B, N, history])."""
    t_now = int(sc.t_now)
    steps = torch.arange(t_now - history + 1, t_now + 1, device=sc.agent_xy.device)
    inside = steps >= 0
    idx = steps.clamp(min=0)
    state = torch.cat(
        [sc.agent_xy[:, :, idx], sc.agent_yaw[:, :, idx, None], sc.agent_speed[:, :, idx, None]],
        -1,
    )
    valid = sc.agent_valid[:, :, idx].bool() & inside
    state = torch.where(valid[..., None], state, torch.zeros_like(state))
    return state, valid


def window_obs(sc: Scenario, history: int) -> dict[str, torch.Tensor]:
    """The encoder's input for the logged past of ``sc`` (:func:`logged_history`)."""
    state, valid = logged_history(sc, history)
    return scene_obs(sc, state[..., :2], state[..., 2], state[..., 3], valid)


def av_future(sc: Scenario, horizon: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The AV's logged future in its frame at now: (xy [B, H, 2] [m], valid [B, H], now_valid
    [B]); 0 at invalid steps."""
    t_now, T = int(sc.t_now), sc.agent_xy.shape[2]
    steps = torch.arange(t_now + 1, t_now + 1 + horizon, device=sc.agent_xy.device)
    inside = steps < T
    idx = steps.clamp(max=T - 1)
    now_ok = sc.agent_valid[:, 0, t_now].bool()
    valid = sc.agent_valid[:, 0, idx].bool() & inside & now_ok[:, None]
    origin, yaw = sc.agent_xy[:, 0, t_now], sc.agent_yaw[:, 0, t_now]
    local = to_local(sc.agent_xy[:, 0, idx], origin[:, None], yaw[:, None])
    return torch.where(valid[..., None], local, 0.0), valid, now_ok


def speed_extrapolation(obs, horizon: int, dt: float) -> torch.Tensor:
    """(v_0 (h + 1) dt, 0) for h = 0..H-1 in the AV frame, v_0 the AV's speed now. [B, H, 2]."""
    B = obs["agent_speed"].shape[0]
    rows = torch.arange(B, device=obs["agent_speed"].device)
    v0 = obs["agent_speed"][rows, 0, obs["t_now"].long()]
    steps = torch.arange(1, horizon + 1, device=v0.device, dtype=v0.dtype) * dt
    x = v0[:, None] * steps
    return torch.stack([x, torch.zeros_like(x)], -1)


# ----------------------------------------------------------------------------- model
class ILModel(nn.Module):
    """Encoder + waypoint head: obs -> AV waypoints [B, H, 2] in its frame at now [m]."""

    def __init__(self, encoder_cfg: VectorNetConfig, cfg: ILConfig = ILConfig()):
        super().__init__()
        if abs(encoder_cfg.polylines.dt - cfg.dt) > 1e-9:
            raise ConfigError("ILConfig.dt must equal the encoder's polylines.dt")
        self.cfg = cfg
        self.encoder = VectorNet(encoder_cfg)
        d = encoder_cfg.hidden
        self.head = nn.Sequential(
            nn.Linear(d, cfg.hidden),
            nn.LayerNorm(cfg.hidden),
            nn.ReLU(),
            nn.Linear(cfg.hidden, cfg.hidden),
            nn.ReLU(),
            nn.Linear(cfg.hidden, cfg.horizon * 2),
        )

    def forward(self, obs) -> torch.Tensor:
        enc = self.encoder(obs)
        out = self.head(enc.scene).reshape(-1, self.cfg.horizon, 2)
        base = speed_extrapolation(obs, self.cfg.horizon, self.cfg.dt).to(out.dtype)
        return base + out


def save_weights(model: ILModel, path: str | os.PathLike, meta: dict | None = None) -> Path:
    """Write the model's configs and weights (module docstring) atomically."""
    return atomic_torch_save(
        {
            "format": WEIGHTS_FORMAT,
            "version": WEIGHTS_VERSION,
            "config": to_dict(model.cfg),
            "encoder_config": to_dict(model.encoder.cfg),
            "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
            "meta": dict(meta or {}),
        },
        path,
    )


def load_weights(path: str | os.PathLike, device: str | torch.device = "cpu") -> ILModel:
    """An :class:`ILModel` (eval mode) from a file of :func:`save_weights` (weights_only load).
    Raises :class:`ILWeightsError` naming the file and field."""
    path = Path(path)
    try:
        data = load_torch(path, "IL planner weights")
        check_header(data, WEIGHTS_FORMAT, WEIGHTS_VERSION, path)
    except FileFormatError as e:
        raise ILWeightsError(str(e)) from None
    for key in ("config", "encoder_config", "state_dict"):
        if not isinstance(data.get(key), dict):
            raise ILWeightsError(f"{path}: field '{key}' is missing or not a mapping")
    check_finite_tensors(data["state_dict"], path, "state_dict", ILWeightsError)
    try:
        cfg = build(ILConfig, data["config"], "config")
        enc_cfg = build(VectorNetConfig, data["encoder_config"], "encoder_config")
        with torch.device("meta"):  # its shapes, without memory (a huge width allocates nothing)
            expected = ILModel(enc_cfg, cfg).state_dict()
    except (ConfigError, RuntimeError, ValueError) as e:
        raise ILWeightsError(f"{path}: {' '.join(str(e).split())}") from None
    check_state_dict(data["state_dict"], expected, path, "state_dict", ILWeightsError)
    model = ILModel(enc_cfg, cfg)
    model.load_state_dict(data["state_dict"])
    return model.to(device).eval()


def load_meta(path: str | os.PathLike) -> dict:
    """The ``meta`` mapping of a weights file."""
    data = load_torch(Path(path), "IL planner weights", ILWeightsError)
    meta = data.get("meta") if isinstance(data, dict) else None
    return dict(meta) if isinstance(meta, dict) else {}


@torch.no_grad()
def reference_trajectory(
    model: ILModel, scenario: Scenario, batch_size: int = 128
) -> tuple[torch.Tensor, torch.Tensor]:
    """The IL plan from each scenario's start (open loop, logged past): (xy [B, H, 2] world
    [m], valid [B, H]) for steps t_now + 1 .. t_now + H; rows whose AV is invalid at now are
    invalid (xy 0). The reference of the metric ``l2_to_il``."""
    device = next(model.parameters()).device
    t_now = int(scenario.t_now)
    out, ok = [], []
    for lo in range(0, scenario.batch_size, batch_size):
        part = scenario.index(torch.arange(lo, min(lo + batch_size, scenario.batch_size)))
        part = part.to(device)
        w = model(window_obs(part, model.cfg.history))
        origin, yaw = part.agent_xy[:, 0, t_now], part.agent_yaw[:, 0, t_now]
        world = to_world(w, origin[:, None].to(w.dtype), yaw[:, None].to(w.dtype))
        now_ok = part.agent_valid[:, 0, t_now].bool()
        out.append(torch.where(now_ok[:, None, None], world, 0.0))
        ok.append(now_ok[:, None].expand(-1, model.cfg.horizon))
    return torch.cat(out), torch.cat(ok)


def as_av(scenario: Scenario, agent: torch.Tensor) -> Scenario:
    """Row b with agent ``agent[b]`` swapped into slot 0 (the AV into its slot): the AV-centric
    view the IL model takes of another road user. agent [B] long."""
    B, N = scenario.agent_valid.shape[:2]
    perm = torch.arange(N, device=scenario.device).expand(B, N).clone()
    j = agent.to(device=scenario.device, dtype=torch.long)
    rows = torch.arange(B, device=scenario.device)
    perm[rows, 0], perm[rows, j] = j, 0

    def take(v: torch.Tensor) -> torch.Tensor:
        idx = perm.view(B, N, *([1] * (v.dim() - 2))).expand(B, N, *v.shape[2:])
        return v.gather(1, idx)

    fields = ("agent_xy", "agent_yaw", "agent_speed", "agent_valid", "agent_size", "agent_type")
    return scenario.replace(**{f: take(getattr(scenario, f)) for f in fields})


@torch.no_grad()
def agent_l2_to_il(
    model: ILModel, scenario: Scenario, agent: torch.Tensor, batch_size: int = 128
) -> torch.Tensor:
    """Mean distance [m] of agent ``agent[b]``'s track in ``scenario`` over the IL model's
    horizon (steps t_now + 1 .. t_now + H where the track is valid) to the model's open-loop plan
    for that agent from its logged past (:func:`as_av`, :func:`reference_trajectory`): how far a
    road user drives from what a driver imitated from data would do in its place. NaN where the
    agent is not valid at now or has no valid step in the horizon. [B] float64."""
    t0, T = int(scenario.t_now), scenario.num_steps
    view = as_av(scenario, agent)
    ref, ok = reference_trajectory(model, view, batch_size)
    H = min(ref.shape[1], T - 1 - t0)
    if H <= 0:
        return torch.full((scenario.batch_size,), math.nan, dtype=torch.float64)
    xy = view.agent_xy[:, 0, t0 + 1 : t0 + 1 + H].to(ref.device, torch.float64)
    m = ok[:, :H] & view.agent_valid[:, 0, t0 + 1 : t0 + 1 + H].to(ok.device)
    d = (xy - ref[:, :H].double()).norm(dim=-1)
    n = m.sum(1)
    out = (d * m).sum(1) / n.clamp(min=1)
    return torch.where(n > 0, out, torch.full_like(out, math.nan)).cpu()


# ----------------------------------------------------------------------------- planner
class ILPlanner:
    """Replans with :class:`ILModel` every ``replan_every`` steps on its own closed-loop
    history and tracks the plan (module docstring)."""

    action_kind = ActionKind.CONTINUOUS

    def __init__(self, model: ILModel):
        self.model = model.eval()
        self.cfg = model.cfg
        self.state: torch.Tensor | None = None
        """Closed-loop history (x, y, yaw, speed) of every agent. Shape: [B, N, Th, 4]."""
        self.valid: torch.Tensor | None = None
        """Shape: [B, N, Th]."""
        self.plan: torch.Tensor | None = None
        """The last plan in world coordinates, its origin first. Shape: [B, H + 1, 2]."""
        self.plan_step: torch.Tensor | None = None
        """Step at which each row's plan was made (-1: none yet). Shape: [B] (long)."""

    def reset(
        self, scenario: Scenario, geometry: L.LaneGeometry, mask: torch.Tensor | None = None
    ) -> None:
        state, valid = logged_history(scenario, self.cfg.history)
        B = state.shape[0]
        plan = torch.zeros(B, self.cfg.horizon + 1, 2, dtype=state.dtype, device=state.device)
        step = torch.full((B,), -1, dtype=torch.long, device=state.device)
        if mask is None or self.state is None or self.state.shape != state.shape:
            self.state, self.valid, self.plan, self.plan_step = state, valid, plan, step
            return
        m = mask.to(state.device).bool()
        self.state = torch.where(m[:, None, None, None], state, self.state)
        self.valid = torch.where(m[:, None, None], valid, self.valid)
        self.plan = torch.where(m[:, None, None], plan, self.plan)
        self.plan_step = torch.where(m, step, self.plan_step)

    def _observe(self, obs: Observation) -> None:
        """Append the current step to the history (a row at its first step already has it)."""
        cur = obs.agent_state.to(self.state.dtype)[:, :, None]
        cur_valid = obs.agent_valid.bool()[:, :, None]
        rolled = torch.cat([self.state[:, :, 1:], cur], 2)
        rolled_valid = torch.cat([self.valid[:, :, 1:], cur_valid], 2)
        same = torch.cat([self.state[:, :, :-1], cur], 2)
        same_valid = torch.cat([self.valid[:, :, :-1], cur_valid], 2)
        first = (obs.step == 0).to(self.state.device)
        self.state = torch.where(first[:, None, None, None], same, rolled)
        self.valid = torch.where(first[:, None, None], same_valid, rolled_valid)

    def _replan(self, obs: Observation, due: torch.Tensor | None) -> None:
        s = self.state
        inputs = scene_obs(obs.scenario, s[..., :2], s[..., 2], s[..., 3], self.valid)
        with torch.no_grad():
            w = self.model(inputs).to(s.dtype)  # [B, H, 2]
        x, y, yaw, _ = obs.ego.to(s.dtype).unbind(-1)
        origin = torch.stack([x, y], -1)
        world = to_world(w, origin[:, None], yaw[:, None])
        plan = torch.cat([origin[:, None], world], 1)
        if due is None:
            self.plan, self.plan_step = plan, obs.step.clone()
        else:
            self.plan = torch.where(due[:, None, None], plan, self.plan)
            self.plan_step = torch.where(due, obs.step, self.plan_step)

    def act(self, obs: Observation) -> torch.Tensor:
        cfg, dt = self.cfg, obs.scenario.dt
        self._observe(obs)
        due, any_due = obs.steps_where(cfg.replan_every)
        never = self.plan_step < 0
        if due is not None:
            due = due | never
            any_due = bool(due.any())
        elif not any_due and bool(never.any()):
            due, any_due = never, True
        if any_due:
            self._replan(obs, due)
        H = cfg.horizon
        e = (obs.step - self.plan_step).clamp(0, H - 1)  # [B]
        pick = lambda i: self.plan.gather(  # noqa: E731
            1, i.clamp(max=H)[:, None, None].expand(-1, 1, 2)
        )[:, 0]
        p_now, p_next, p_look = pick(e), pick(e + 1), pick(e + cfg.lookahead)
        x, y, yaw, v = obs.ego.to(self.plan.dtype).unbind(-1)
        p = torch.stack([x, y], -1)
        d = p_look - p
        far = d.norm(dim=-1) > cfg.min_lookahead
        heading_ref = torch.where(far, torch.atan2(d[:, 1], d[:, 0]), yaw)
        u = torch.stack([torch.cos(heading_ref), torch.sin(heading_ref)], -1)
        v_star = (p_next - p_now).norm(dim=-1) / dt
        e_lon = ((p_now - p) * u).sum(-1)
        v_ref = (v_star + e_lon / cfg.tau).clamp(min=0.0)
        accel = ((v_ref - v) / max(cfg.tau_speed, dt)).clamp(-cfg.max_brake, cfg.max_accel)
        rate = wrap_angle(heading_ref - yaw) / max(cfg.tau_heading, dt)
        v_safe = torch.where(v >= 0, v.clamp(min=MIN_SPEED), v.clamp(max=-MIN_SPEED))
        max_sin = math.sin(math.atan(0.5 * math.tan(MAX_STEER)))
        sin_beta = (rate * HALF_LENGTH / v_safe).clamp(-max_sin, max_sin)
        steer = steer_for_slip(sin_beta).clamp(-MAX_STEER, MAX_STEER)
        out = torch.stack([accel, steer], -1)
        return out.to(obs.ego.dtype)  # finite for a finite AV state: a NaN in stays NaN


def default(path: str | os.PathLike | None = None, device: str = "cpu") -> ILPlanner:
    """An :class:`ILPlanner` with the shipped weights (``marl_edit/assets/planner_il.pt``) or
    those at ``path``."""
    path = Path(path) if path is not None else SHIPPED_WEIGHTS
    if not path.is_file():
        raise ILWeightsError(
            f"{path}: no IL planner weights; write them with "
            "'marl-edit pretrain planner-il --install' (or pass a weights file)"
        )
    return ILPlanner(load_weights(path, device))
