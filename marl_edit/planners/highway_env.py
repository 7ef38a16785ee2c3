"""Drive a marl-edit planner inside real highway-env, and the same seeds in our simulator.

:func:`evaluate` runs a planner (the :mod:`marl_edit.sim.planner` protocol) as highway-env's
controlled vehicle: every env step, :class:`RoadView` turns the live highway-env road (its lanes,
through :func:`marl_edit.sources.highway.road_to_map`, every vehicle and obstacle) into a B = 1
:class:`~marl_edit.scenario.Scenario` whose "now" is the current step, builds the
planner's :class:`~marl_edit.sim.planner.Observation` of it through our own engine
(:func:`marl_edit.sim.engine.observe`), and maps the planner's action onto highway-env's action
space. :func:`evaluate_marl_edit` takes the same initial states (the same highway-env resets)
and rolls the planner out in :func:`marl_edit.sim.rollout` with IDM/MOBIL traffic instead.

Set-up of the highway-env side (highway-env's default config of the env id, plus):

- ``action``: ``ContinuousAction`` for :attr:`ActionKind.CONTINUOUS` planners (the planner's
  (accel [m/s^2], steer [rad]) map linearly onto its normalised [-1, 1] actions with the action
  type's own ``acceleration_range`` (-5, 5) and ``steering_range`` (-pi/4, pi/4); outside them
  highway-env clips, which the result counts as ``clipped_fraction``), or
  ``DiscreteMetaAction`` for :attr:`ActionKind.META` planners (the same five meta-action indices
  and target speeds as our ``sim.controllers``). highway-v0 and merge-v0 default to
  ``DiscreteMetaAction``; a continuous planner needs ``ContinuousAction``.
- ``policy_frequency`` 10 and ``simulation_frequency`` 10 (defaults 1 and 15 Hz): the planner
  protocol calls ``act`` once per 0.1 s step (an IDM controller holding one steering angle for
  the default 1 s weaves off its lane), and 15 Hz is no multiple of 10 Hz (highway-env would then
  simulate 1/15 s per 0.1 s step). 10 Hz is our ``dt``: both simulators integrate the same Euler
  bicycle at the same step, so what differs between them is the traffic model, not integration.
- Episode length: highway-env's own ``duration`` where the env has one (highway-v0: 40 s = 400
  steps, ended at exactly that many steps); merge-v0 has none (it ends only at a crash or past
  x = 370 m), so :data:`MAX_DURATION` caps it.

What differs in :func:`evaluate_marl_edit` (and whether it matters):

- traffic: our batched IDM/MOBIL (:mod:`marl_edit.sim.idm`) with highway-env's default
  ``IDMVehicle`` parameters for every driver, from each vehicle's state at reset (desired speed =
  its speed then, capped by the lane's limit, as highway-env's ``target_speed``; highway-v0's
  lanes are limited to 30 m/s, merge-v0's to 20 m/s, so merge-v0's merging car's target of 30 m/s
  is 20 in both). highway-v0 draws a per-vehicle IDM exponent (``randomize_behavior``: DELTA in
  [3.5, 4.5]) that we do not copy. highway-env staggers each vehicle's MOBIL decisions (its
  ``timer`` starts at a position-dependent offset in [0, 1) s); ours decide every 1 s, all at
  once, so several cars may pick the same gap. highway-env's other vehicles crash into each other
  (and stop); ours pass through each other (only the AV is checked). These change *which* seeds
  crash or stall, not how a crash is counted;
- termination: ours runs the same number of steps and ends an episode at its first collision
  (the collided AV stops) or, for merge-v0, at ``MergeEnv._is_terminated``'s x > 370 m, applied
  to our trajectory (:data:`END_X`);
- collisions: exact SAT boxes in both (highway-env's ``_is_colliding`` is also SAT after a
  circle pre-check), checked after every 0.1 s step in both;
- the AV: highway-env's ``Vehicle`` is the same bicycle (parity-tested in ``tests/sim``), with
  the same speed limits (``Vehicle.clip_actions``), but ``ContinuousAction`` limits the planner
  to accel +-5 m/s^2 and steer +-pi/4 rad, where ours holds it to the bounds highway-env puts on
  the vehicles it drives itself, ``IDMVehicle.ACC_MAX`` = 6 m/s^2 and
  ``ControlledVehicle.MAX_STEERING_ANGLE`` = pi/3 (:func:`marl_edit.sim.bicycle.clip_action`).
  The IDM planner (accel to +-6 m/s^2, steer to pi/3) exceeds highway-env's ranges when it brakes
  hardest and at a standstill (full lock in front of merge-v0's ramp end), ours never;
  ``clipped_actions`` (per episode: ``episode_clipped_actions``) counts each side's clipped
  steps.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import numpy as np
import torch

from marl_edit.errors import InputError
from marl_edit.geometry import lanes as L
from marl_edit.scenario import AgentType, Scenario
from marl_edit.sim import engine
from marl_edit.sim.observation import KinematicsConfig
from marl_edit.sim.planner import ActionKind, Observation, Planner
from marl_edit.sources.highway import preserve_idm_class_params, road_to_map

FREQUENCY = 10
"""Policy and simulation frequency of the highway-env side [Hz] (our ``dt`` = 0.1 s)."""
MAX_DURATION = 40.0
"""Episode cap for envs without a ``duration`` (merge-v0) [s]."""
END_X = {"MergeEnv": 370.0}
"""highway-env env classes that end an episode once the ego passes x [m] (``_is_terminated``)."""
ACTION_TYPES = {
    ActionKind.CONTINUOUS: "ContinuousAction",
    ActionKind.META: "DiscreteMetaAction",
}
KINEMATICS_KEYS = {
    "vehicles_count",
    "features",
    "features_range",
    "absolute",
    "normalize",
    "clip",
    "see_behind",
    "include_obstacles",
}


class HighwayEnvEvalError(InputError):
    """A request our adapter cannot honour (an observation or action type it does not mirror)."""


# ------------------------------------------------------------------------------------ set-up
def env_config(action_kind: ActionKind, config: dict | None = None) -> dict:
    """The overrides of highway-env's default config (module docstring), then ``config``."""
    out = {
        "action": {"type": ACTION_TYPES[ActionKind(action_kind)]},
        "policy_frequency": FREQUENCY,
        "simulation_frequency": FREQUENCY,
    }
    out.update(dict(config or {}))
    return out


def make_env(env_id: str, action_kind: ActionKind, config: dict | None = None):
    """``gymnasium.make(env_id, config=...)`` with :func:`env_config`'s overrides."""
    import gymnasium
    import highway_env  # noqa: F401  (registers the env ids)

    cfg = env_config(action_kind, config)
    # highway-env constructs (and resets) an env in __init__, and merge-v0's reward evaluates
    # ``action in [0, 2]``, which raises for an array action: build it with the meta action type,
    # make the (unreported) reward terms see no action, then switch the action type; the next
    # reset builds the continuous action type and its vehicle.
    first = {**cfg, "action": {"type": ACTION_TYPES[ActionKind.META]}}
    try:
        env = gymnasium.make(env_id, config=first)
    except gymnasium.error.Error as e:
        raise HighwayEnvEvalError(f"env {env_id!r}: {e}") from None
    u = env.unwrapped
    if cfg["action"] != first["action"]:
        rewards = u._rewards
        u._rewards = lambda action: rewards(None)
        u.configure({"action": cfg["action"]})
    return env


def kinematics_config(observation: dict) -> KinematicsConfig:
    """Our :class:`KinematicsConfig` of a highway-env ``{"type": "Kinematics", ...}`` config."""
    kind = observation.get("type")
    if kind != "Kinematics":
        raise HighwayEnvEvalError(
            f"observation type {kind!r}: only 'Kinematics' is mirrored by marl_edit.sim.observation"
        )
    unknown = sorted(set(observation) - KINEMATICS_KEYS - {"type"})
    if unknown:
        raise HighwayEnvEvalError(
            f"Kinematics observation option {unknown[0]!r} is not mirrored; known: "
            f"{', '.join(sorted(KINEMATICS_KEYS))}"
        )
    kw: dict[str, Any] = {k: v for k, v in observation.items() if k in KINEMATICS_KEYS}
    if "features" in kw:
        kw["features"] = tuple(kw["features"])
    if kw.get("features_range") is not None:
        kw["features_range"] = tuple(
            (f, float(lo), float(hi)) for f, (lo, hi) in kw["features_range"].items()
        )
    return KinematicsConfig(**kw)


def episode_steps(env) -> int:
    """Steps of one episode: highway-env's ``duration`` (or :data:`MAX_DURATION`) x frequency."""
    cfg = env.unwrapped.config
    return int(round(float(cfg.get("duration", MAX_DURATION)) * cfg["policy_frequency"]))


# ------------------------------------------------------------------------------------ adapter
def _state(obj) -> list[float]:
    """(x [m], y [m], yaw [rad], speed [m/s]) of a highway-env vehicle or object."""
    return [float(obj.position[0]), float(obj.position[1]), float(obj.heading), float(obj.speed)]


class RoadView:
    """Our view of one live highway-env env: its road now as a B = 1 scenario, and the planner's
    observation of it.

    The lane map is converted once (highway-env's road network does not change during an
    episode); vehicles and obstacles are read at every call. Agent 0 is the controlled vehicle,
    then ``road.vehicles`` in highway-env's order; ``road.objects`` are undrivable regions.
    The observation's y normalisation uses the ego's side-lane count at the first
    :meth:`observe`, as highway-env's ``KinematicObservation`` caches its ``features_range`` at
    its first (reset) observation.
    """

    def __init__(self, env, action_kind: ActionKind, dtype: torch.dtype = torch.float64):
        self.env = env.unwrapped
        self.dtype = dtype
        network = self.env.road.network
        self.lane_map = road_to_map(network)
        m = self.lane_map

        def one(a, dt=None):
            return torch.as_tensor(a, dtype=dt)[None]

        self._lanes = {
            "lane_xy": one(m.xy, dtype),
            "lane_valid": one(m.valid),
            "lane_width": one(m.width, dtype),
            "lane_speed_limit": one(m.speed_limit, dtype),
            "lane_left": one(m.left),
            "lane_right": one(m.right),
            "lane_succ": one(m.succ),
        }
        self.config = engine.SimConfig(
            action_kind, kinematics_config(self.env.config["observation"])
        )
        self._n_side: torch.Tensor | None = None

    def scenario(self) -> Scenario:
        """The road now: B = 1, T = 2 (step 1 invalid), ``t_now`` = 0, ``dt`` = 1 / policy frequency."""
        road, ego = self.env.road, self.env.vehicle
        vehicles = [ego] + [v for v in road.vehicles if v is not ego]
        state = torch.tensor([_state(v) for v in vehicles], dtype=self.dtype)  # [N, 4]
        size = torch.tensor([[v.LENGTH, v.WIDTH] for v in vehicles], dtype=self.dtype)
        n = len(vehicles)
        # T = 2: "now" and one unobserved future step (``sim.traffic.log_path`` needs T >= 2).
        xy = state[None, :, None, :2].expand(1, n, 2, 2)
        valid = torch.tensor([True, False]).expand(1, n, 2)
        objects = list(road.objects)
        if objects:
            region = torch.tensor(
                [[*_state(o)[:3], o.LENGTH, o.WIDTH] for o in objects], dtype=self.dtype
            )[None]
            region_valid = torch.ones(1, len(objects), dtype=torch.bool)
        else:  # one padded slot
            region = torch.zeros(1, 1, 5, dtype=self.dtype)
            region_valid = torch.zeros(1, 1, dtype=torch.bool)
        return Scenario(
            agent_xy=xy.contiguous(),
            agent_yaw=state[None, :, None, 2].expand(1, n, 2).contiguous(),
            agent_speed=state[None, :, None, 3].expand(1, n, 2).contiguous(),
            agent_valid=valid.contiguous(),
            agent_size=size[None],
            agent_type=torch.full((1, n), int(AgentType.CAR), dtype=torch.long),
            **self._lanes,
            region_box=region,
            region_valid=region_valid,
            dt=1.0 / self.env.config["policy_frequency"],
            t_now=0,
            scenario_id=(f"highway-env:{self.env.spec.id if self.env.spec else '?'}",),
        )

    def ego_lane(self) -> int:
        """Our index of the controlled vehicle's ``lane_index``."""
        return self.lane_map.index_of[tuple(self.env.vehicle.lane_index)]

    def sim_state(self) -> engine.SimState:
        """The road now as a one-step engine state (the AV's lane is highway-env's own)."""
        state = engine.reset(self.scenario(), self.config, horizon=1)
        lane = torch.tensor([self.ego_lane()])
        if self._n_side is None:
            self._n_side = L.count_side_lanes(
                state.scenario.lane_left, state.scenario.lane_right, lane[:, None]
            )[:, 0]
        return dataclasses.replace(state, ego_lane=lane, n_side=self._n_side)

    def observe(self, step: int) -> Observation:
        """The planner's observation of the road now, ``step`` env steps into the episode."""
        obs = engine.observe(self.sim_state())
        return dataclasses.replace(obs, step=torch.tensor([step]), common_step=step)


def to_env_action(env, action_kind: ActionKind, action: torch.Tensor) -> tuple[Any, bool]:
    """A planner's action [1, 2] or [1] as highway-env's action; True if it had to be clipped.

    Continuous: u = -1 + 2 (a - a_lo) / (a_hi - a_lo) per component (inverse of highway-env's
    ``utils.lmap(u, [-1, 1], range)``), clipped to [-1, 1].
    """
    if action_kind is ActionKind.META:
        return int(action.reshape(-1)[0]), False
    a = action.reshape(-1).double().numpy()
    at = env.unwrapped.action_type
    lo = np.array([at.acceleration_range[0], at.steering_range[0]], dtype=float)
    hi = np.array([at.acceleration_range[1], at.steering_range[1]], dtype=float)
    u = -1.0 + 2.0 * (a - lo) / (hi - lo)
    clipped = bool((np.abs(u) > 1.0 + 1e-9).any())
    return np.clip(u, -1.0, 1.0).astype(np.float32), clipped


# ------------------------------------------------------------------------------------ runs
def _summary(name, env_id, seed, crashed, steps, speeds, t0, kind, clipped) -> dict:
    n = len(crashed)
    all_speeds = np.concatenate(speeds) if speeds else np.zeros(0)
    extra = {}
    if kind is ActionKind.CONTINUOUS:
        extra["clipped_fraction"] = sum(clipped) / max(1, sum(steps))
    return {
        "sim": name,
        "env_id": env_id,
        "episodes": n,
        "seed": seed,
        "collisions": int(sum(crashed)),
        "collision_rate": float(sum(crashed)) / n,
        "mean_speed": float(all_speeds.mean()) if all_speeds.size else float("nan"),
        "steps": int(sum(steps)),
        "episode_crashed": [bool(c) for c in crashed],
        "episode_steps": [int(s) for s in steps],
        "clipped_actions": int(sum(clipped)),
        "episode_clipped_actions": [int(c) for c in clipped],
        **extra,
        "wall_s": round(time.perf_counter() - t0, 3),
    }


def _check_args(episodes, seed):
    for name, v in (("episodes", episodes), ("seed", seed)):
        if isinstance(v, bool) or not isinstance(v, int) or v < (1 if name == "episodes" else 0):
            raise HighwayEnvEvalError(
                f"{name} must be an int >= {int(name == 'episodes')}, got {v!r}"
            )


def evaluate(
    planner: Planner,
    env_id: str = "highway-v0",
    episodes: int = 100,
    seed: int = 0,
    config: dict | None = None,
) -> dict:
    """Drive ``planner`` as highway-env's controlled vehicle for ``episodes`` episodes.

    Episode i: ``gymnasium.make(env_id)`` with :func:`env_config`, ``reset(seed=seed + i)``, then
    one planner call per env step until highway-env terminates (crash, or merge-v0's end) or
    truncates, at most :func:`episode_steps` steps. ``config`` overrides highway-env options.

    Returns ``collision_rate`` (crashed episodes / episodes), ``mean_speed`` (ego speed after
    every step of every episode [m/s]), ``clipped_actions`` (steps whose continuous action
    left highway-env's action range; 0 for meta-actions) and, for a continuous planner,
    ``clipped_fraction`` (of the steps), per-episode ``episode_crashed`` / ``episode_steps`` /
    ``episode_clipped_actions``, ``episodes``, ``steps``, ``seed``, ``env_id``, ``wall_s``.
    Seeded: all but ``wall_s`` are the same for the same arguments.
    """
    _check_args(episodes, seed)
    t0 = time.perf_counter()
    kind = ActionKind(planner.action_kind)
    crashed, steps, speeds, clipped = [], [], [], []
    for i in range(episodes):
        with preserve_idm_class_params():
            env = make_env(env_id, kind, config)
            env.reset(seed=seed + i)
            view = RoadView(env, kind)
            limit = episode_steps(env)
            state = view.sim_state()
            planner.reset(state.scenario, state.geometry)
            ego_speed, crash, k, n_clipped = [], False, 0, 0
            while k < limit:
                action, was_clipped = to_env_action(env, kind, planner.act(view.observe(k)))
                n_clipped += was_clipped
                _, _, terminated, truncated, _ = env.step(action)
                k += 1
                ego_speed.append(float(env.unwrapped.vehicle.speed))
                crash = bool(env.unwrapped.vehicle.crashed)
                if terminated or truncated:
                    break
            env.close()
        crashed.append(crash)
        steps.append(k)
        speeds.append(np.asarray(ego_speed))
        clipped.append(n_clipped)
    return _summary("highway-env", env_id, seed, crashed, steps, speeds, t0, kind, clipped)


def initial_scenarios(
    env_id: str, action_kind: ActionKind, episodes: int, seed: int, config: dict | None = None
) -> tuple[Scenario, KinematicsConfig, int, float | None]:
    """highway-env's reset state of seeds ``seed .. seed + episodes - 1`` as one batch, with the
    observation config, the episode length in steps and the env's end x (or None)."""
    rows = []
    for i in range(episodes):
        with preserve_idm_class_params():
            env = make_env(env_id, action_kind, config)
            env.reset(seed=seed + i)
            view = RoadView(env, action_kind)
            rows.append(view.scenario())
            obs_cfg, horizon = view.config.obs_config, episode_steps(env)
            end_x = END_X.get(type(env.unwrapped).__name__)
            env.close()
    return Scenario.stack(rows).validate(), obs_cfg, horizon, end_x


def evaluate_marl_edit(
    planner: Planner,
    env_id: str = "highway-v0",
    episodes: int = 100,
    seed: int = 0,
    config: dict | None = None,
) -> dict:
    """The metrics of :func:`evaluate` from our simulator, on the same seeds.

    Each episode starts from highway-env's reset state of ``seed + i`` (:func:`initial_scenarios`)
    and is rolled out (all episodes as one batch) for :func:`episode_steps` steps with IDM/MOBIL
    traffic; an episode ends at its first collision or, where highway-env ends it there, once the
    AV passes :data:`END_X`. ``clipped_actions``: the steps of the episodes whose continuous
    action our engine clipped to the vehicle bounds (:func:`marl_edit.sim.bicycle.clip_action`).
    Differences in set-up: the module docstring.
    """
    from marl_edit.sim.rollout import rollout

    _check_args(episodes, seed)
    t0 = time.perf_counter()
    kind = ActionKind(planner.action_kind)
    sc, obs_cfg, horizon, end_x = initial_scenarios(env_id, kind, episodes, seed, config)
    out = rollout(sc, planner, horizon, traffic="idm", reactive=True, obs_config=obs_cfg)
    ego = out.ego[:, 1:]  # state after step k + 1, [B, H, 4]
    end = out.collision.clone()
    if end_x is not None:
        end |= ego[..., 0] > end_x
    any_end = end.any(-1)
    last = torch.where(
        any_end, end.long().argmax(-1), torch.full_like(any_end, horizon - 1, dtype=torch.long)
    )
    crashed = out.collision.gather(1, last[:, None])[:, 0]
    steps = (last + 1).tolist()
    speeds = [ego[b, : steps[b], 3].double().numpy() for b in range(episodes)]
    upto = torch.arange(horizon)[None, :] <= last[:, None]
    clipped = (out.action_clipped & upto).sum(-1).tolist()  # the episode's steps only
    return _summary("marl-edit", env_id, seed, crashed.tolist(), steps, speeds, t0, kind, clipped)
