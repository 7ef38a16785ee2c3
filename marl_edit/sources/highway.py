"""Scenarios from highway-env's own road networks and its own IDM/MOBIL traffic.

For each scenario a highway-env environment builds its road network (``highway``, ``merge`` or
``intersection``); the lanes become our polylines and the traffic is highway-env's own
``IDMVehicle`` population, simulated by highway-env itself at 10 Hz and sampled every 0.1 s.
Densities, desired speeds and driver parameters are drawn from a seeded generator, so one seed
gives the same tensors twice. Agent 0 is the AV: highway-env's controlled vehicle, swapped for an
IDM/MOBIL driver while recording so its logged future is a plausible human-like one.

highway-env's frame (y to the right of +x) is the project's frame; nothing is mirrored here.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from marl_edit.config.fields import check_int, check_number
from marl_edit.scenario import AgentType, Scenario, ScenarioError

WORLDS = ("highway", "merge", "intersection")

CURVE_SPACING = 1.0
"""Sampling step of curved lanes (sine, circular, poly) into polylines [m]."""
SUCCESSOR_TOLERANCE = 0.5
"""Max distance between a lane's end and another's start to count as successor [m]."""


class HighwayError(ScenarioError):
    """A bad request for highway-env traffic (unknown world, bad count or seed)."""


@dataclasses.dataclass(frozen=True)
class TrafficConfig:
    """Knobs of the recorded highway-env traffic. Ranges are sampled uniformly per scenario."""

    n_agents: int = 30
    """Agents kept per scenario, AV included (the ones closest to the AV at t_now)."""
    history_steps: int = 10
    """Steps of history before now (1 s at 10 Hz)."""
    future_steps: int = 50
    """Steps after now (5 s at 10 Hz)."""
    warmup_steps: int = 20
    """Simulated steps before the recorded window starts, to let traffic settle."""
    vehicles_count: tuple[int, int] = (25, 40)
    """Number of other vehicles spawned (highway, merge)."""
    density: tuple[float, float] = (0.8, 1.6)
    """highway-env ``vehicles_density`` (highway)."""
    lanes_count: tuple[int, int] = (3, 4)
    """Lanes of the highway world (inclusive range)."""
    target_speed: tuple[float, float] = (20.0, 30.0)
    """Desired speed of highway/merge drivers [m/s]."""
    time_wanted: tuple[float, float] = (1.0, 2.0)
    """IDM desired time gap [s]."""
    distance_wanted: tuple[float, float] = (8.0, 12.0)
    """IDM jam distance, front-to-centre as in highway-env [m]."""
    comfort_acc_max: tuple[float, float] = (2.0, 4.0)
    """IDM comfortable acceleration [m/s^2]."""
    comfort_acc_min: tuple[float, float] = (-5.0, -3.0)
    """IDM comfortable deceleration [m/s^2]."""
    politeness: tuple[float, float] = (0.0, 0.5)
    """MOBIL politeness factor."""
    delta: tuple[float, float] = (3.5, 4.5)
    """IDM velocity exponent."""

    def __post_init__(self):
        for name, low in (
            ("n_agents", 1),
            ("history_steps", 0),
            ("future_steps", 1),
            ("warmup_steps", 0),
        ):
            check_int(f"TrafficConfig.{name}", getattr(self, name), low)
        # (field, integer range, lower bound, the bound is strict)
        ranges = (
            ("vehicles_count", True, 1, False),
            ("lanes_count", True, 1, False),
            ("density", False, 0.0, True),
            ("target_speed", False, 0.0, True),
            ("time_wanted", False, 0.0, True),
            ("distance_wanted", False, 0.0, True),
            ("comfort_acc_max", False, 0.0, True),
            ("comfort_acc_min", False, None, False),
            ("politeness", False, 0.0, False),
            ("delta", False, 0.0, True),
        )
        for name, integer, low, strict in ranges:
            v = getattr(self, name)
            where = f"TrafficConfig.{name}"
            if not isinstance(v, tuple) or len(v) != 2:
                raise ValueError(f"{where} must be a (low, high) pair, got {v!r}")
            for i, x in enumerate(v):
                if integer:
                    check_int(f"{where}[{i}]", x, low)
                else:
                    check_number(f"{where}[{i}]", x, low=low, strict=strict)
            if v[0] > v[1]:
                raise ValueError(f"{where} range is empty: {v}")
        if self.comfort_acc_min[1] >= 0:
            raise ValueError(
                f"TrafficConfig.comfort_acc_min must be < 0 (a deceleration), got "
                f"{self.comfort_acc_min!r}"
            )


# ------------------------------------------------------------------------------------ map
@dataclasses.dataclass
class LaneMap:
    """A highway-env road network as polylines (numpy, one scenario)."""

    xy: np.ndarray  # [L, P, 2]
    valid: np.ndarray  # [L, P]
    width: np.ndarray  # [L]
    speed_limit: np.ndarray  # [L]
    left: np.ndarray  # [L]
    right: np.ndarray  # [L]
    succ: np.ndarray  # [L, S]
    index_of: dict  # highway-env LaneIndex (from, to, id) -> our lane index


def _sample_lane(lane) -> np.ndarray:
    from highway_env.road.lane import StraightLane

    if type(lane) is StraightLane:
        s = np.array([0.0, lane.length])
    else:
        n = max(2, int(np.ceil(lane.length / CURVE_SPACING)) + 1)
        s = np.linspace(0.0, lane.length, n)
    return np.stack([lane.position(si, 0.0) for si in s])


def road_to_map(network) -> LaneMap:
    """Convert a ``highway_env.road.road.RoadNetwork`` into lane polylines and topology.

    Neighbours follow highway-env's ``side_lanes``: within one (from, to) road, lane id - 1 is the
    driver's left (highway-env's ``LANE_LEFT``) and id + 1 the right. Successors are lanes whose
    start lies within :data:`SUCCESSOR_TOLERANCE` of this lane's end.
    """
    indices, polylines, widths, limits = [], [], [], []
    for _from, tos in network.graph.items():
        for _to, lanes in tos.items():
            for _id, lane in enumerate(lanes):
                indices.append((_from, _to, _id))
                polylines.append(_sample_lane(lane))
                widths.append(lane.width_at(0.0))
                limits.append(lane.speed_limit or 0.0)
    index_of = {idx: i for i, idx in enumerate(indices)}
    n_lanes = len(indices)
    n_pts = max(len(p) for p in polylines)
    xy = np.zeros((n_lanes, n_pts, 2))
    valid = np.zeros((n_lanes, n_pts), dtype=bool)
    for i, p in enumerate(polylines):
        xy[i, : len(p)] = p
        valid[i, : len(p)] = True
    left = np.full(n_lanes, -1, dtype=np.int64)
    right = np.full(n_lanes, -1, dtype=np.int64)
    for i, (_from, _to, _id) in enumerate(indices):
        left[i] = index_of.get((_from, _to, _id - 1), -1)
        right[i] = index_of.get((_from, _to, _id + 1), -1)
    starts = np.stack([p[0] for p in polylines])
    ends = np.stack([p[-1] for p in polylines])
    close = np.linalg.norm(ends[:, None] - starts[None], axis=-1) < SUCCESSOR_TOLERANCE
    np.fill_diagonal(close, False)
    n_succ = max(1, int(close.sum(1).max()))
    succ = np.full((n_lanes, n_succ), -1, dtype=np.int64)
    for i in range(n_lanes):
        js = np.nonzero(close[i])[0]
        succ[i, : len(js)] = js
    return LaneMap(
        xy, valid, np.asarray(widths, float), np.asarray(limits, float), left, right, succ, index_of
    )


# ------------------------------------------------------------------------------------ worlds
def _env_class(world: str):
    from highway_env.envs.highway_env import HighwayEnv
    from highway_env.envs.intersection_env import IntersectionEnv
    from highway_env.envs.merge_env import MergeEnv

    classes = {"highway": HighwayEnv, "merge": MergeEnv, "intersection": IntersectionEnv}
    if world not in classes:
        raise HighwayError(f"unknown world {world!r}; known worlds: {', '.join(WORLDS)}")
    return classes[world]


def _u(rng: np.random.Generator, r: tuple[float, float]) -> float:
    return float(rng.uniform(r[0], r[1]))


def _set_driver(vehicle, rng: np.random.Generator, cfg: TrafficConfig, target_speed: float | None):
    """Per-vehicle IDM/MOBIL parameters (instance attributes shadow highway-env's class ones)."""
    vehicle.TIME_WANTED = _u(rng, cfg.time_wanted)
    vehicle.DISTANCE_WANTED = _u(rng, cfg.distance_wanted)
    vehicle.COMFORT_ACC_MAX = _u(rng, cfg.comfort_acc_max)
    vehicle.COMFORT_ACC_MIN = _u(rng, cfg.comfort_acc_min)
    vehicle.POLITENESS = _u(rng, cfg.politeness)
    vehicle.DELTA = _u(rng, cfg.delta)
    if target_speed is not None:
        vehicle.target_speed = target_speed


def _make_env(world: str, rng: np.random.Generator, cfg: TrafficConfig):
    cls = _env_class(world)
    config = {"simulation_frequency": 10, "policy_frequency": 10, "offscreen_rendering": True}
    if world == "highway":
        config.update(
            lanes_count=int(rng.integers(cfg.lanes_count[0], cfg.lanes_count[1] + 1)),
            vehicles_count=int(rng.integers(cfg.vehicles_count[0], cfg.vehicles_count[1] + 1)),
            vehicles_density=_u(rng, cfg.density),
        )
    elif world == "intersection":
        config.update(initial_vehicle_count=10, spawn_probability=0.6)
    env = cls(config=config)
    with preserve_idm_class_params():
        env.reset(seed=int(rng.integers(2**31 - 1)))
    return env


@contextlib.contextmanager
def preserve_idm_class_params():
    """Restore ``IDMVehicle``'s class-level parameters on exit.

    ``MergeEnv._make_vehicles`` assigns IDMVehicle *class* attributes (DISTANCE_WANTED,
    COMFORT_ACC_MAX, ...), which would leak into every later highway-env simulation in the
    process. Wrap merge resets in this.
    """
    from highway_env.vehicle.behavior import IDMVehicle

    saved = {k: v for k, v in vars(IDMVehicle).items() if k.isupper()}
    try:
        yield
    finally:
        for k, v in saved.items():
            setattr(IDMVehicle, k, v)


def _populate_merge(env, rng: np.random.Generator, cfg: TrafficConfig) -> None:
    """Add IDM/MOBIL vehicles on the main road and the ramp with a minimum gap.

    Spawn points are limited so that a driver at its desired speed stays on the mapped road
    (which ends at x = 460 m) until the recorded window ends.
    """
    from highway_env.vehicle.behavior import IDMVehicle

    road = env.road
    duration = 0.1 * (cfg.warmup_steps + cfg.history_steps + 1 + cfg.future_steps)
    road_end = max(lane.end[0] for lane in road.network.lanes_list() if hasattr(lane, "end"))
    count = int(rng.integers(cfg.vehicles_count[0], cfg.vehicles_count[1] + 1)) // 2
    lanes = [("a", "b", 0), ("a", "b", 1), ("j", "k", 0)]
    for _ in range(count * 4):
        if len(road.vehicles) > count:
            break
        lane_index = lanes[int(rng.integers(len(lanes)))]
        lane = road.network.get_lane(lane_index)
        speed = _u(rng, cfg.target_speed)
        s = float(rng.uniform(0.0, lane.length))
        pos = lane.position(s, 0.0)
        if pos[0] + speed * duration > road_end - 10.0:
            continue
        if any(np.linalg.norm(v.position - pos) < 15.0 for v in road.vehicles):
            continue
        v = IDMVehicle(road, pos, lane.heading_at(s), speed=speed)
        _set_driver(v, rng, cfg, speed)
        road.vehicles.append(v)


def _swap_ego_for_idm(env, rng, cfg: TrafficConfig):
    """Replace the controlled vehicle by an IDM/MOBIL driver at the same state."""
    from highway_env.vehicle.behavior import IDMVehicle

    road = env.road
    ego = env.vehicle
    idm = IDMVehicle.create_from(ego)
    idm.route = getattr(ego, "route", None)
    target = ego.target_speed if env.__class__.__name__ == "IntersectionEnv" else None
    _set_driver(idm, rng, cfg, target if target is not None else _u(rng, cfg.target_speed))
    road.vehicles[road.vehicles.index(ego)] = idm
    return idm


def record(world: str, seed: int, cfg: TrafficConfig = TrafficConfig()) -> dict:
    """Simulate one highway-env scenario and return numpy arrays of one window (B axis absent)."""
    rng = np.random.default_rng(seed)
    env = _make_env(world, rng, cfg)
    road = env.road
    if world == "merge":
        _populate_merge(env, rng, cfg)
    for v in road.vehicles:
        if v is not env.vehicle and hasattr(v, "TIME_WANTED"):
            _set_driver(v, rng, cfg, _u(rng, cfg.target_speed) if world != "intersection" else None)
    ego = _swap_ego_for_idm(env, rng, cfg)
    total = cfg.warmup_steps + cfg.history_steps + 1 + cfg.future_steps
    t_now = cfg.history_steps
    tracks: dict[int, dict] = {}
    order: list = []
    dt = 0.1
    for step in range(total):
        if world == "intersection" and step > 0 and step % 10 == 0:
            env._clear_vehicles()
            new = env._spawn_vehicle(spawn_probability=env.config["spawn_probability"])
            if new is not None:
                _set_driver(new, rng, cfg, None)
        t = step - cfg.warmup_steps
        if t >= 0:
            for v in road.vehicles:
                key = id(v)
                if key not in tracks:
                    tracks[key] = {"v": v, "xy": {}, "yaw": {}, "speed": {}}
                    order.append(key)
                tr = tracks[key]
                tr["xy"][t] = v.position.copy()
                tr["yaw"][t] = float(v.heading)
                tr["speed"][t] = float(v.speed)
        road.act()
        road.step(dt)
    steps = cfg.history_steps + 1 + cfg.future_steps
    keys = [id(ego)] + [k for k in order if k != id(ego)]
    if id(ego) not in tracks:
        raise RuntimeError(f"{world} seed {seed}: the AV was removed from the road while recording")
    if len(tracks[id(ego)]["xy"]) != steps:  # e.g. cleared by IntersectionEnv at its exit
        raise RuntimeError(
            f"{world} seed {seed}: the AV left the road while recording "
            f"(logged {len(tracks[id(ego)]['xy'])} of {steps} steps)"
        )
    n_all = len(keys)
    xy = np.zeros((n_all, steps, 2))
    yaw = np.zeros((n_all, steps))
    speed = np.zeros((n_all, steps))
    valid = np.zeros((n_all, steps), dtype=bool)
    size = np.zeros((n_all, 2))
    for i, k in enumerate(keys):
        tr = tracks[k]
        for t, p in tr["xy"].items():
            xy[i, t] = p
            yaw[i, t] = tr["yaw"][t]
            speed[i, t] = tr["speed"][t]
            valid[i, t] = True
        size[i] = (tr["v"].LENGTH, tr["v"].WIDTH)
    # Keep the AV and the n_agents - 1 agents closest to it at t_now (then over the window).
    d = np.linalg.norm(xy - xy[0:1, t_now : t_now + 1], axis=-1)
    d = np.where(valid, d, np.inf)
    key_now = np.where(valid[:, t_now], d[:, t_now], 1e6 + d.min(1))
    key_now[0] = -1.0
    keep = np.argsort(key_now, kind="stable")[: cfg.n_agents]
    keep = keep[np.isfinite(key_now[keep])]
    lane_map = road_to_map(road.network)
    objects = [o for o in road.objects]
    region = np.array(
        [[o.position[0], o.position[1], o.heading, o.LENGTH, o.WIDTH] for o in objects]
    ).reshape(-1, 5)
    env.close()
    return {
        "agent_xy": xy[keep],
        "agent_yaw": yaw[keep],
        "agent_speed": speed[keep],
        "agent_valid": valid[keep],
        "agent_size": size[keep],
        "agent_type": np.full(len(keep), int(AgentType.CAR), dtype=np.int64),
        "lane_xy": lane_map.xy,
        "lane_valid": lane_map.valid,
        "lane_width": lane_map.width,
        "lane_speed_limit": lane_map.speed_limit,
        "lane_left": lane_map.left,
        "lane_right": lane_map.right,
        "lane_succ": lane_map.succ,
        "region_box": region,
        "region_valid": np.ones(len(region), dtype=bool),
        "t_now": t_now,
    }


def _to_scenario(arrays: dict, sid: str, dtype: torch.dtype, device) -> Scenario:
    tensors = {}
    for k, v in arrays.items():
        if k == "t_now":
            continue
        t = torch.as_tensor(v)
        t = t.to(dtype) if t.is_floating_point() else t
        tensors[k] = t.unsqueeze(0).to(device)
    if tensors["region_box"].shape[1] == 0:  # keep one padded slot
        tensors["region_box"] = torch.zeros(1, 1, 5, dtype=dtype, device=device)
        tensors["region_valid"] = torch.zeros(1, 1, dtype=torch.bool, device=device)
    return Scenario(**tensors, dt=0.1, t_now=int(arrays["t_now"]), scenario_id=(sid,))


def _record_job(args):
    world, child_seed, cfg = args
    return record(world, child_seed, cfg)


def cache_key(world: str, n: int, seed: int, config: TrafficConfig) -> str:
    """Content key of a generation request (world, n, seed, traffic config, highway-env version)."""
    import hashlib
    import json
    from importlib.metadata import version

    payload = {
        "world": world,
        "n": n,
        "seed": seed,
        "config": dataclasses.asdict(config),
        "highway_env": version("highway-env"),
        "recorder": 2,
    }
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:16]


def _scene_files(cache_dir: Path, world: str, n: int, seed: int, config: TrafficConfig):
    """Where the ``n`` scenes of a generation request are cached one by one: ``scenes/`` of
    ``cache_dir``, named by world, the request's key without ``n``, and the scene's index."""
    family = cache_key(world, 0, seed, config)
    return [cache_dir / "scenes" / f"{world}-{family}-{i:05d}.scn.safetensors" for i in range(n)]


def default_cache_dir() -> Path:
    """``$MARL_EDIT_CACHE`` or ``~/.cache/marl-edit``."""
    return Path(os.environ.get("MARL_EDIT_CACHE", Path.home() / ".cache" / "marl-edit"))


def generate(
    world: str,
    n: int,
    seed: int,
    *,
    config: TrafficConfig = TrafficConfig(),
    device: torch.device | str = "cpu",
    dtype: torch.dtype = torch.float32,
    workers: int = 1,
    cache_dir: str | os.PathLike | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> Scenario:
    """``n`` scenarios of ``world`` recorded from highway-env traffic, as one batch.

    Scenario ``i`` uses the child seed ``SeedSequence(seed).spawn(n)[i]``: same seed, same
    tensors, whatever ``workers`` is. ``workers > 1`` records in that many processes.
    ``cache_dir`` reuses (or writes) ``<world>-<key>.scn.safetensors`` there.
    ``progress(done, total)`` is called after each scenario if given.
    """
    if world not in WORLDS:  # fail fast on unknown world names (before importing highway-env)
        raise HighwayError(f"unknown world {world!r}; known worlds: {', '.join(WORLDS)}")
    for name, v, low in (("n", n, 1), ("seed", seed, 0), ("workers", workers, 1)):
        check_int(f"generate: {name}", v, low, HighwayError)
    cache_path = None
    if cache_dir is not None:
        cache_path = (
            Path(cache_dir) / f"{world}-{cache_key(world, n, seed, config)}.scn.safetensors"
        )
        if cache_path.is_file():
            from marl_edit.scenario import load

            out = load(cache_path, device=device).to(dtype=dtype)
            if progress is not None:
                progress(n, n)
            return out  # a cache hit imports no highway-env (seconds of imports)
    # Scene i depends on (world, seed, i, config) alone (the i-th child seed does not depend on
    # n): each is cached on its own too, so a pool reuses the scenes of any other pool of the
    # same world, seed and config (the first 16 scenes of a 64-scene pool are the 16-scene one).
    scene_files = _scene_files(Path(cache_dir), world, n, seed, config) if cache_dir else None
    scenes: dict[int, Scenario] = {}
    if scene_files is not None:
        from marl_edit.scenario import load

        scenes = {i: load(f) for i, f in enumerate(scene_files) if f.is_file()}
    children = np.random.SeedSequence(seed).spawn(n)
    todo = [i for i in range(n) if i not in scenes]
    jobs = [(world, int(children[i].generate_state(1)[0]), config) for i in todo]
    if jobs:
        _env_class(world)
    done = len(scenes)
    if progress is not None and done:
        progress(done, n)
    if workers > 1 and len(jobs) > 1:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        chunk = max(1, len(jobs) // (4 * workers))
        with ProcessPoolExecutor(
            min(workers, len(jobs)), mp_context=mp.get_context("spawn")
        ) as pool:
            results = []
            for arrays in pool.map(_record_job, jobs, chunksize=chunk):
                results.append(arrays)
                if progress is not None:
                    progress(done + len(results), n)
    else:
        results = []
        for job in jobs:
            results.append(_record_job(job))
            if progress is not None:
                progress(done + len(results), n)
    # Built and cached in float64 so that a cache hit equals a fresh call for every dtype.
    for i, a in zip(todo, results, strict=True):
        scenes[i] = _to_scenario(a, f"highway-env:{world}:seed={seed}:{i}", torch.float64, "cpu")
        if scene_files is not None:
            from marl_edit.scenario import save

            save(scenes[i], scene_files[i])
    scenarios = [scenes[i] for i in range(n)]
    out = Scenario.stack(scenarios).pad(agents=config.n_agents).validate()
    if cache_path is not None:
        from marl_edit.scenario import save

        save(out, cache_path)
    return out.to(device, dtype=dtype)


def map_scenario(network, dtype: torch.dtype = torch.float64) -> tuple[Scenario, LaneMap]:
    """A one-agent placeholder scenario (B = 1) holding the lane map of a highway-env
    ``RoadNetwork``, with the :class:`LaneMap` that indexes its lanes. For parity checks
    against highway-env vehicles driving on ``network``."""
    m = road_to_map(network)

    def one(a, dt=None):
        return torch.as_tensor(a, dtype=dt)[None]

    sc = Scenario(
        agent_xy=torch.zeros(1, 1, 1, 2, dtype=dtype),
        agent_yaw=torch.zeros(1, 1, 1, dtype=dtype),
        agent_speed=torch.zeros(1, 1, 1, dtype=dtype),
        agent_valid=torch.ones(1, 1, 1, dtype=torch.bool),
        agent_size=torch.tensor([[[5.0, 2.0]]], dtype=dtype),
        agent_type=torch.zeros(1, 1, dtype=torch.long),
        lane_xy=one(m.xy, dtype),
        lane_valid=one(m.valid),
        lane_width=one(m.width, dtype),
        lane_speed_limit=one(m.speed_limit, dtype),
        lane_left=one(m.left),
        lane_right=one(m.right),
        lane_succ=one(m.succ),
        region_box=torch.zeros(1, 1, 5, dtype=dtype),
        region_valid=torch.zeros(1, 1, dtype=torch.bool),
        t_now=0,
    )
    return sc.validate(), m
