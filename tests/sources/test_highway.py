"""Tests of the highway-env source: real (small) highway-env simulations, maps and the cache.

Each world is generated once per module (n=2) and shared by the structural checks; the
determinism, multiprocessing and cache tests generate again on purpose.
"""

from __future__ import annotations

import dataclasses

import pytest
import torch

from marl_edit.errors import MarlEditError
from marl_edit.scenario import AgentType, Scenario, ScenarioError
from marl_edit.scenario.scenario import FIELDS
from marl_edit.sources import highway
from marl_edit.sources.highway import (
    SUCCESSOR_TOLERANCE,
    WORLDS,
    TrafficConfig,
    cache_key,
    generate,
    road_to_map,
)

N_SCENES = 2
SEED = 0
CFG = TrafficConfig()


@pytest.fixture(scope="module")
def batches() -> dict[str, Scenario]:
    return {world: generate(world, N_SCENES, SEED) for world in WORLDS}


def assert_same(a: Scenario, b: Scenario):
    for k in FIELDS:
        x, y = getattr(a, k), getattr(b, k)
        assert x.dtype == y.dtype and torch.equal(x, y), k
    assert (a.dt, a.t_now, a.scenario_id) == (b.dt, b.t_now, b.scenario_id)


# ----------------------------------------------------------------------------- structure
@pytest.mark.parametrize("world", WORLDS)
def test_batch_shape_and_time_axis(batches, world):
    s = batches[world]
    assert s.validate() is s
    assert s.batch_size == N_SCENES
    assert s.num_agents == CFG.n_agents
    assert s.num_steps == CFG.history_steps + 1 + CFG.future_steps
    assert s.t_now == CFG.history_steps
    assert s.dt == pytest.approx(0.1)
    assert s.dtype == torch.float32
    assert s.scenario_id == tuple(f"highway-env:{world}:seed={SEED}:{i}" for i in range(N_SCENES))


@pytest.mark.parametrize("world", WORLDS)
def test_av_is_valid_over_the_whole_window(batches, world):
    s = batches[world]
    assert s.agent_valid[:, 0].all()
    assert (s.agent_size[:, 0] > 0).all()


@pytest.mark.parametrize("world", WORLDS)
def test_agents_are_sorted_by_distance_to_the_av_at_t_now(batches, world):
    s = batches[world]
    t = s.t_now
    for b in range(s.batch_size):
        now = s.agent_valid[b, :, t]
        n_now = int(now.sum())
        assert n_now >= 2, "a scene with the AV alone does not exercise the agent selection"
        assert now[:n_now].all(), "agents valid at t_now come first"
        d = (s.agent_xy[b, :n_now, t] - s.agent_xy[b, 0, t]).norm(dim=-1)
        assert (d[1:] >= d[:-1] - 1e-4).all()
        exists = s.agent_exists[b]
        k = int(exists.sum())
        assert exists[:k].all(), "padding agents come last"
        assert s.agent_type[b, :k].eq(int(AgentType.CAR)).all()
        assert s.agent_type[b, k:].eq(int(AgentType.OTHER)).all()


@pytest.mark.parametrize("world", WORLDS)
def test_lanes_are_real_polylines_about_4m_wide(batches, world):
    s = batches[world]
    real = s.lane_valid.any(-1)
    assert real.any(-1).all()
    n_pts = s.lane_valid.sum(-1)
    assert (n_pts[real] >= 2).all()
    assert torch.allclose(s.lane_width[real], torch.tensor(4.0), atol=0.5)
    assert (s.lane_length[real] > 1.0).all()
    seg = (s.lane_xy[:, :, 1:] - s.lane_xy[:, :, :-1]).norm(dim=-1)
    seg_valid = s.lane_valid[:, :, 1:] & s.lane_valid[:, :, :-1]
    assert (seg[seg_valid] > 0.0).all(), "no repeated polyline points"


@pytest.mark.parametrize("world", WORLDS)
def test_left_and_right_neighbours_are_consistent(batches, world):
    s = batches[world]
    for b in range(s.batch_size):
        left, right = s.lane_left[b].tolist(), s.lane_right[b].tolist()
        for i, (j_left, j_right) in enumerate(zip(left, right, strict=True)):
            assert j_left != i and j_right != i
            if j_left >= 0:
                assert right[j_left] == i, (i, j_left)
            if j_right >= 0:
                assert left[j_right] == i, (i, j_right)


@pytest.mark.parametrize("world", WORLDS)
def test_successors_connect_end_to_start(batches, world):
    s = batches[world]
    n_links = 0
    for b in range(s.batch_size):
        n_pts = s.lane_valid[b].sum(-1)
        for i in range(s.num_lanes):
            end = s.lane_xy[b, i, n_pts[i] - 1]
            for j in s.lane_succ[b, i].tolist():
                if j < 0:
                    continue
                n_links += 1
                assert j != i
                assert (s.lane_xy[b, j, 0] - end).norm() < SUCCESSOR_TOLERANCE, (b, i, j)
    if world in ("merge", "intersection"):
        assert n_links > 0, f"{world} has connected road segments"


def test_merge_has_the_end_of_ramp_obstacle(batches):
    s = batches["merge"]
    assert s.region_valid.any(-1).all()
    box = s.region_box[s.region_valid]
    assert (box[:, 3:] > 0).all()


@pytest.mark.parametrize("world", ["highway", "merge"])
def test_no_logged_agent_is_off_the_mapped_road(batches, world):
    # Not intersection: highway-env pushes crashed vehicles apart there, off the lane strips.
    from marl_edit.sim.rules import offroad

    s = batches[world]
    r = offroad(s)
    bad = r.violated & r.checked
    assert r.checked[:, 0].all()
    assert not bad.any(), bad.nonzero()[:5].tolist()


# ----------------------------------------------------------------------------- determinism
@pytest.mark.parametrize("world", WORLDS)
def test_same_seed_gives_identical_tensors(batches, world):
    calls = []
    again = generate(
        world, N_SCENES, SEED, progress=lambda done, total: calls.append((done, total))
    )
    assert_same(batches[world], again)
    assert calls == [(1, N_SCENES), (2, N_SCENES)]


@pytest.mark.parametrize("world", WORLDS)
def test_different_seed_gives_different_tensors(batches, world):
    other = generate(world, N_SCENES, SEED + 1)
    a, b = batches[world], other
    assert a.agent_xy.shape != b.agent_xy.shape or not torch.equal(a.agent_xy, b.agent_xy)
    # and the two scenarios inside one batch differ from each other
    assert not torch.equal(a.agent_xy[0], a.agent_xy[1])


def test_two_workers_give_the_same_tensors_as_one():
    one = generate("merge", 2, 3, workers=1)
    two = generate("merge", 2, 3, workers=2)
    assert_same(one, two)


def test_float64_is_the_float32_recording_at_full_precision(batches):
    s64 = generate("merge", N_SCENES, SEED, dtype=torch.float64)
    assert s64.dtype == torch.float64
    assert_same(batches["merge"], s64.to(dtype=torch.float32))


def test_record_refuses_a_window_the_av_does_not_last():
    # Seed 2 of this config: IntersectionEnv clears the AV at its exit after 140 of 311 steps.
    cfg = TrafficConfig(warmup_steps=0, history_steps=10, future_steps=300)
    with pytest.raises(RuntimeError, match="AV left the road"):
        highway.record("intersection", 2, cfg)


# ----------------------------------------------------------------------------- arguments
def test_unknown_world_names_it_and_lists_known_ones():
    with pytest.raises(ScenarioError) as info:
        generate("roundabout-x", 1, 0)
    msg = str(info.value)
    assert "'roundabout-x'" in msg
    for world in WORLDS:
        assert world in msg


@pytest.mark.parametrize("n", [0, -3])
def test_n_below_one_raises(n):
    with pytest.raises(ScenarioError, match=f"n must be >= 1, got {n}"):
        generate("highway", n, 0)


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        (dict(n_agents=0), "n_agents"),
        (dict(history_steps=-1), "history_steps"),
        (dict(future_steps=0), "future_steps"),
        (dict(vehicles_count=(40, 25)), "vehicles_count"),
        (dict(target_speed=(30.0, 20.0)), "target_speed"),
    ],
)
def test_traffic_config_rejects_bad_values(changes, field):
    with pytest.raises(ValueError, match=field):
        TrafficConfig(**changes)


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        (dict(n_agents=2.0), "TrafficConfig.n_agents must be an int, got 2.0"),
        (dict(warmup_steps=-1), "TrafficConfig.warmup_steps must be >= 0, got -1"),
        (dict(vehicles_count=(0, 5)), "TrafficConfig.vehicles_count[0] must be >= 1, got 0"),
        (dict(lanes_count=(2, 3.5)), "TrafficConfig.lanes_count[1] must be an int, got 3.5"),
        (dict(density=(0.0, 1.0)), "TrafficConfig.density[0] must be > 0, got 0.0"),
        (
            dict(density=(1.0, float("nan"))),
            "TrafficConfig.density[1] must be a finite number, got nan",
        ),
        (
            dict(target_speed=(20.0, float("inf"))),
            "TrafficConfig.target_speed[1] must be a finite number, got inf",
        ),
        (dict(time_wanted=(-1.0, 1.0)), "TrafficConfig.time_wanted[0] must be > 0, got -1.0"),
        (dict(distance_wanted=(0.0, 5.0)), "TrafficConfig.distance_wanted[0] must be > 0"),
        (dict(comfort_acc_max=(0.0, 2.0)), "TrafficConfig.comfort_acc_max[0] must be > 0"),
        (dict(comfort_acc_min=(-5.0, 1.0)), "TrafficConfig.comfort_acc_min must be < 0"),
        (dict(politeness=(-0.1, 0.5)), "TrafficConfig.politeness[0] must be >= 0, got -0.1"),
        (dict(delta=(0.0, 4.0)), "TrafficConfig.delta[0] must be > 0, got 0.0"),
        (dict(delta=(4.0,)), "TrafficConfig.delta must be a (low, high) pair, got (4.0,)"),
    ],
)
def test_traffic_config_checks_each_field(changes, message):
    with pytest.raises(ValueError) as info:
        TrafficConfig(**changes)
    assert str(info.value).startswith(message), str(info.value)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("highway", 1, -1), "generate: seed must be >= 0, got -1"),
        (("highway", 1, 0.5), "generate: seed must be an int, got 0.5"),
        (("highway", 2.0, 0), "generate: n must be an int, got 2.0"),
    ],
)
def test_generate_checks_its_arguments(args, message):
    with pytest.raises(highway.HighwayError, match=message) as info:
        generate(*args)
    assert isinstance(info.value, MarlEditError)
    with pytest.raises(highway.HighwayError, match="workers must be >= 1, got 0"):
        generate("highway", 1, 0, workers=0)


def test_traffic_config_accepts_a_single_point_range():
    assert TrafficConfig(lanes_count=(3, 3)).lanes_count == (3, 3)


def test_traffic_config_is_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        CFG.n_agents = 3  # type: ignore[misc]


# ----------------------------------------------------------------------------- cache
def test_cache_writes_a_file_and_hits_it(tmp_path, monkeypatch):
    first = generate("merge", 1, 5, cache_dir=tmp_path)
    path = tmp_path / f"merge-{cache_key('merge', 1, 5, CFG)}.scn.safetensors"
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name, "scenes"]

    def no_recording(*args, **kwargs):
        raise AssertionError("cache miss: record() was called")

    monkeypatch.setattr(highway, "record", no_recording)
    calls = []
    second = generate("merge", 1, 5, cache_dir=tmp_path, progress=lambda *a: calls.append(a))
    assert_same(first, second)
    assert calls == [(1, 1)]
    # A hit in another dtype equals a fresh call in that dtype (the file keeps full precision).
    hit64 = generate("merge", 1, 5, cache_dir=tmp_path, dtype=torch.float64)
    monkeypatch.undo()
    assert_same(hit64, generate("merge", 1, 5, dtype=torch.float64))
    # Another request is another file, so it records.
    monkeypatch.setattr(highway, "record", no_recording)
    with pytest.raises(AssertionError, match="cache miss"):
        generate("merge", 1, 6, cache_dir=tmp_path)


def test_a_pool_reuses_the_cached_scenes_of_another_pool_of_its_seed(tmp_path, monkeypatch):
    """Scene i depends on (world, seed, i, config), not on the pool size: a 2-scene pool is
    read from a 3-scene pool's scenes without recording, bit for bit a fresh build; a 4-scene
    pool records only its fourth scene; another seed shares nothing."""
    three = generate("merge", 3, 7, cache_dir=tmp_path, dtype=torch.float64)
    recorded = []
    real = highway.record

    def counted(world, seed, cfg):
        recorded.append(seed)
        return real(world, seed, cfg)

    monkeypatch.setattr(highway, "record", counted)
    two = generate("merge", 2, 7, cache_dir=tmp_path, dtype=torch.float64)
    assert recorded == []
    assert_same(two, three.index([0, 1]))
    four = generate("merge", 4, 7, cache_dir=tmp_path, dtype=torch.float64)
    assert len(recorded) == 1
    monkeypatch.undo()
    assert_same(two, generate("merge", 2, 7, dtype=torch.float64))
    assert_same(four, generate("merge", 4, 7, dtype=torch.float64))
    monkeypatch.setattr(highway, "record", counted)
    generate("merge", 1, 8, cache_dir=tmp_path)
    assert len(recorded) == 2


def test_cache_key_depends_on_every_input():
    base = cache_key("merge", 2, 0, CFG)
    assert base == cache_key("merge", 2, 0, TrafficConfig())
    others = {
        cache_key("highway", 2, 0, CFG),
        cache_key("merge", 3, 0, CFG),
        cache_key("merge", 2, 1, CFG),
        cache_key("merge", 2, 0, TrafficConfig(n_agents=10)),
    }
    assert base not in others and len(others) == 4


# ----------------------------------------------------------------------------- road_to_map
def test_road_to_map_of_a_straight_four_lane_road():
    from highway_env.road.road import RoadNetwork

    m = road_to_map(RoadNetwork.straight_road_network(4, length=500.0, speed_limit=25.0))
    assert m.xy.shape == (4, 2, 2)
    assert m.valid.all()
    assert m.left.tolist() == [-1, 0, 1, 2]
    assert m.right.tolist() == [1, 2, 3, -1]
    assert m.width.tolist() == [4.0] * 4
    assert m.speed_limit.tolist() == [25.0] * 4
    assert (m.succ == -1).all()
    assert m.index_of == {("0", "1", i): i for i in range(4)}
    for i in range(4):  # lane i runs along +x at y = 4 i (y to the right)
        assert m.xy[i].tolist() == [[0.0, 4.0 * i], [500.0, 4.0 * i]]


def test_road_to_map_links_consecutive_segments():
    from highway_env.road.road import RoadNetwork

    net = RoadNetwork.straight_road_network(2, length=100.0, nodes_str=("a", "b"))
    net = RoadNetwork.straight_road_network(
        2, start=100.0, length=50.0, nodes_str=("b", "c"), net=net
    )
    m = road_to_map(net)
    first = [m.index_of[("a", "b", i)] for i in range(2)]
    second = [m.index_of[("b", "c", i)] for i in range(2)]
    for i in range(2):
        assert m.succ[first[i]].tolist()[:1] == [second[i]]
        assert set(m.succ[first[i]].tolist()) <= {second[i], -1}
        assert (m.succ[second[i]] == -1).all()
    # neighbours stay within one road
    assert m.right[first[0]] == first[1] and m.left[second[1]] == second[0]


def test_merge_world_does_not_leak_highway_env_class_parameters():
    from highway_env.vehicle.behavior import IDMVehicle

    before = {k: v for k, v in vars(IDMVehicle).items() if k.isupper()}
    generate("merge", 1, 11)
    after = {k: v for k, v in vars(IDMVehicle).items() if k.isupper()}
    assert before == after
