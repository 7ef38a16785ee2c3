"""Parity of our batched ``Kinematics`` observation with highway-env's ``KinematicObservation``.

Every test builds a real highway-env scene (``HighwayEnv`` or ``MergeEnv``), copies the state of
every vehicle and obstacle and the road network into tensors, and compares
:func:`marl_edit.sim.observation.kinematics_observation` with ``KinematicObservation.observe()``.
highway-env caches ``features_range`` on its first ``observe`` call, so every comparison builds a
fresh ``KinematicObservation``.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from highway_env.envs.common.observation import KinematicObservation
from highway_env.envs.highway_env import HighwayEnv
from highway_env.envs.merge_env import MergeEnv

from marl_edit.geometry import lanes as L
from marl_edit.scenario import Scenario
from marl_edit.sim.observation import KinematicsConfig, kinematics_observation
from marl_edit.sources.highway import map_scenario

ATOL = 1e-5  # highway-env returns float32; our inputs are float64
IDLE = 1
MID = 15
"""Observer index inside the traffic of a 30-vehicle highway scene (vehicles ahead and behind)."""


_map_scenario = map_scenario  # (network, dtype) -> (Scenario, LaneMap)


@dataclasses.dataclass
class Scene:
    """One highway-env scene as our tensors (B = 1). C candidates: vehicles, then obstacles."""

    map_scenario: Scenario
    ego_state: torch.Tensor  # [1, 4]
    ego_lane: torch.Tensor  # [1]
    n_side_lanes: torch.Tensor  # [1]
    other_state: torch.Tensor  # [1, C, 4]
    other_valid: torch.Tensor  # [1, C]
    other_is_vehicle: torch.Tensor  # [1, C]


def _state(obj) -> list[float]:
    return [float(obj.position[0]), float(obj.position[1]), float(obj.heading), float(obj.speed)]


def _observer(env, observer: int):
    """``road.vehicles[observer]`` (0 is the controlled vehicle, at the back of the traffic)."""
    return env.unwrapped.road.vehicles[observer]


def _scene(env, observer: int = 0) -> Scene:
    u = env.unwrapped
    sc, m = _map_scenario(u.road.network)
    ego = _observer(env, observer)
    vehicles = [v for v in u.road.vehicles if v is not ego]
    objects = list(u.road.objects)
    rows = [_state(v) for v in vehicles] + [_state(o) for o in objects]
    other = torch.tensor(rows, dtype=torch.float64).view(1, -1, 4)
    is_vehicle = torch.tensor([[True] * len(vehicles) + [False] * len(objects)])
    ego_state = torch.tensor([_state(ego)], dtype=torch.float64)
    lane = torch.tensor([m.index_of[tuple(ego.lane_index)]])
    n_side = L.count_side_lanes(sc.lane_left, sc.lane_right, lane[:, None])[:, 0]
    assert n_side.item() == len(u.road.network.all_side_lanes(ego.lane_index))
    return Scene(sc, ego_state, lane, n_side, other, torch.ones_like(is_vehicle), is_vehicle)


def _ours(scene: Scene, cfg: KinematicsConfig) -> np.ndarray:
    geom = L.LaneGeometry.from_scenario(scene.map_scenario)
    obs = kinematics_observation(
        geom,
        scene.ego_state,
        scene.ego_lane,
        scene.n_side_lanes,
        scene.other_state,
        scene.other_valid,
        cfg,
        scene.other_is_vehicle,
    )
    return obs[0].numpy()


def _reference(env, cfg: KinematicsConfig, observer: int = 0) -> np.ndarray:
    """A fresh highway-env observation type (its features_range cache starts empty)."""
    kwargs = {
        "vehicles_count": cfg.vehicles_count,
        "features": list(cfg.features),
        "absolute": cfg.absolute,
        "normalize": cfg.normalize,
        "clip": cfg.clip,
        "see_behind": cfg.see_behind,
        "include_obstacles": cfg.include_obstacles,
    }
    if cfg.features_range is not None:
        kwargs["features_range"] = {f: [lo, hi] for f, lo, hi in cfg.features_range}
    obs_type = KinematicObservation(env.unwrapped, **kwargs)
    obs_type.observer_vehicle = _observer(env, observer)
    return obs_type.observe()


def _highway(seed: int, steps: int, lanes: int = 4, vehicles: int = 30):
    env = HighwayEnv(
        config={
            "observation": {"type": "Kinematics"},
            "lanes_count": lanes,
            "vehicles_count": vehicles,
        }
    )
    env.reset(seed=seed)
    for _ in range(steps):  # IDLE; 15 simulation steps each: lane changes give varied headings
        env.step(IDLE)
    return env


def _merge(steps: int):
    env = MergeEnv(config={"observation": {"type": "Kinematics"}})
    env.reset(seed=steps)
    for _ in range(steps):
        env.step(IDLE)
    return env


def _check(env, cfg: KinematicsConfig, observer: int = 0) -> np.ndarray:
    ours, ref = _ours(_scene(env, observer), cfg), _reference(env, cfg, observer)
    assert ours.shape == ref.shape
    np.testing.assert_allclose(ours, ref, atol=ATOL, rtol=0)
    return ref


# ------------------------------------------------------------------------------ highway
@pytest.mark.parametrize("seed", range(12))
def test_default_config_matches_highway_env(seed):
    env = _highway(seed, steps=seed % 4, lanes=3 + seed % 2)
    ref = _check(env, KinematicsConfig())
    assert ref[:, 0].sum() >= 3  # the scene has traffic in view
    _check(env, KinematicsConfig(), observer=MID)  # an observer inside the traffic


@pytest.mark.parametrize("seed", range(4))
def test_ego_lane_from_closest_lane_matches_lane_index(seed):
    """Our closest_lane (with heading) picks highway-env's ``lane_index`` of every vehicle."""
    env = _highway(seed, steps=2)
    u = env.unwrapped
    sc, m = _map_scenario(u.road.network)
    geom = L.LaneGeometry.from_scenario(sc)
    state = torch.tensor([_state(v) for v in u.road.vehicles], dtype=torch.float64)[None]
    ours = L.closest_lane(geom, state[..., :2], state[..., 2])[0].tolist()
    assert ours == [m.index_of[tuple(v.lane_index)] for v in u.road.vehicles]


@pytest.mark.parametrize("seed", range(4))
def test_see_behind_matches(seed):
    env = _highway(100 + seed, steps=2)
    _check(env, KinematicsConfig(see_behind=True))
    ref = _check(env, KinematicsConfig(see_behind=True), observer=MID)
    # vehicles more than 2 lengths behind the observer are seen only with see_behind
    assert (ref[1:, 1] < 0).any()
    assert not np.array_equal(ref, _reference(env, KinematicsConfig(), observer=MID))


@pytest.mark.parametrize("seed", range(3))
def test_absolute_coordinates_match(seed):
    _check(_highway(200 + seed, steps=1), KinematicsConfig(absolute=True))


@pytest.mark.parametrize("seed", range(3))
def test_extra_features_match(seed):
    features = ("presence", "x", "y", "vx", "vy", "heading", "cos_h", "sin_h")
    env = _highway(300 + seed, steps=3)
    ref = _check(env, KinematicsConfig(features=features))
    assert np.abs(ref[:, 5]).max() > 0  # headings are not all zero after a few steps
    _check(env, KinematicsConfig(features=features, absolute=True, see_behind=True), MID)


@pytest.mark.parametrize("seed", range(3))
def test_vehicles_count_8_matches(seed):
    env = _highway(400 + seed, steps=2)
    _check(env, KinematicsConfig(vehicles_count=8))
    _check(env, KinematicsConfig(vehicles_count=8, see_behind=True), observer=MID)


def test_explicit_features_range_and_no_normalisation_match():
    env = _highway(500, steps=2)
    rng = (("x", -100.0, 100.0), ("y", -12.0, 12.0), ("vx", -20.0, 20.0), ("vy", -20.0, 20.0))
    _check(env, KinematicsConfig(features_range=rng))
    _check(env, KinematicsConfig(features_range=rng, clip=False))
    _check(env, KinematicsConfig(normalize=False))


def test_few_vehicles_pad_with_zero_rows():
    env = _highway(600, steps=0, lanes=2, vehicles=2)
    ref = _check(env, KinematicsConfig(vehicles_count=8))
    assert (ref[3:] == 0).all()


# ------------------------------------------------------------------------------ merge
@pytest.mark.parametrize("steps", [0, 3, 5, 7, 9])
@pytest.mark.parametrize("see_behind", [False, True])
def test_merge_world_with_obstacle_matches(steps, see_behind):
    """MergeEnv has an ``Obstacle`` at the end of the ramp's last lane: a trailing candidate with
    ``other_is_vehicle=False`` (obstacles obey the behind filter even with see_behind)."""
    env = _merge(steps)
    for count in (5, 8):
        _check(env, KinematicsConfig(vehicles_count=count, see_behind=see_behind))
    _check(env, KinematicsConfig(vehicles_count=8, include_obstacles=False))


def test_merge_obstacle_is_observed():
    """The scenes above include one where the obstacle is in view (x row = its position)."""
    env = _merge(5)
    u = env.unwrapped
    (obstacle,) = u.road.objects
    ref = _check(env, KinematicsConfig(vehicles_count=8, absolute=True, normalize=False))
    assert np.isclose(ref[:, 1], obstacle.position[0]).any()


# ------------------------------------------------------------------------------ batch
def test_batched_equals_one_by_one():
    """B scenes (highway with 3 and 4 lanes, merge) in one call equal one call each."""
    envs = [_highway(700 + i, steps=i % 3, lanes=3 + i % 2) for i in range(5)] + [
        _merge(4),
        _merge(6),
    ]
    scenes = [_scene(e) for e in envs]
    cfg = KinematicsConfig(vehicles_count=6, see_behind=True)
    singles = [_ours(s, cfg) for s in scenes]
    for env, single in zip(envs, singles, strict=True):
        np.testing.assert_allclose(single, _reference(env, cfg), atol=ATOL, rtol=0)

    stacked = Scenario.stack([s.map_scenario for s in scenes])
    geom = L.LaneGeometry.from_scenario(stacked)
    c = max(s.other_state.shape[1] for s in scenes)

    def pad(t, fill):
        extra = c - t.shape[1]
        return torch.cat([t, torch.full((1, extra, *t.shape[2:]), fill, dtype=t.dtype)], 1)

    batched = kinematics_observation(
        geom,
        torch.cat([s.ego_state for s in scenes]),
        torch.cat([s.ego_lane for s in scenes]),
        torch.cat([s.n_side_lanes for s in scenes]),
        torch.cat([pad(s.other_state, 0.0) for s in scenes]),
        torch.cat([pad(s.other_valid, False) for s in scenes]),
        cfg,
        torch.cat([pad(s.other_is_vehicle, True) for s in scenes]),
    )
    assert batched.shape == (len(scenes), 6, 5)
    for b, single in enumerate(singles):
        np.testing.assert_allclose(batched[b].numpy(), single, atol=1e-12, rtol=0)
