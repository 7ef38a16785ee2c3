"""The simulate job in-process: summary fields, its counts on scenes of known outcome, its
text report, and the device check."""

from pathlib import Path

import pytest

from marl_edit.jobs import simulate
from marl_edit.sim.traffic import TrafficMode
from marl_edit.sources.highway import TrafficConfig

KEEPS_SPEED = str(Path(__file__).resolve().parents[1] / "planners" / "plugins" / "constant.py")


def test_run_returns_the_summary(tmp_path, monkeypatch):
    from marl_edit.planners import IDMPlanner
    from marl_edit.sim.rollout import rollout
    from marl_edit.sources.highway import generate

    monkeypatch.setenv("MARL_EDIT_CACHE", str(tmp_path))
    traffic = TrafficConfig(n_agents=6, vehicles_count=(6, 8))
    cfg = simulate.Config(
        n=1, seed=2, horizon=10, workers=1, cache=False, quiet=True, traffic=traffic
    )
    s = simulate.run(cfg)
    assert s["scenarios"] == 1 and s["horizon_steps"] == 10 and s["world"] == "highway"
    assert not (tmp_path / "scenarios").exists()  # cache = False writes nothing
    # the counts are those of an independent drive of the same recording
    out = rollout(generate("highway", 1, 2, config=traffic), IDMPlanner(), 10)
    assert s["collisions"] == int(out.collided.sum())
    assert s["at_fault_collisions"] == int(out.collided_at_fault.sum())
    assert s["offroad"] == int(out.went_offroad.sum())
    text = simulate.report(s)
    assert text.startswith("highway: 1 scenarios, seed 2, planner idm, replay traffic, 10 steps")
    assert "collision rate" in text and "off-road rate" in text


def test_run_counts_the_collisions_and_offroad_of_scenes_it_must_have(tmp_path, monkeypatch):
    """Four hand-built scenes stand in the job's scenario cache (the file ``generate`` reads for
    this request); a planner that keeps its speed and heading drives them 2 s:

    0. at 20 m/s behind a stopped car 30 m ahead (25 m between the boxes): it runs into it
       after 1.3 s, front contact, at fault;
    1. the same car ahead driving 20 m/s too: nothing;
    2. standing, a car 21 m behind at 30 m/s rear-ends it after 0.6 s: not at fault;
    3. at 10 m/s heading 0.3 rad off the lane (3 m/s sideways, the road's edge 2 m away):
       off the road within 1 s, nothing to hit.

    So 2 collisions, 1 at fault, 1 off-road, of 4."""
    from marl_edit.scenario import Scenario, save
    from marl_edit.sources.highway import cache_key
    from marl_edit.sources.synthetic import AgentSpec, make_scenario

    def scene(*agents):
        return make_scenario(list(agents), steps=31, t_now=10)

    scenes = Scenario.stack(
        [
            scene(AgentSpec(0.0, 0.0, speed=20.0), AgentSpec(30.0, 0.0)),
            scene(AgentSpec(0.0, 0.0, speed=20.0), AgentSpec(30.0, 0.0, speed=20.0)),
            scene(AgentSpec(0.0, 0.0), AgentSpec(-21.0, 0.0, speed=30.0)),
            scene(AgentSpec(0.0, 0.0, yaw=-0.3, speed=10.0), AgentSpec(0.0, 8.0, speed=10.0)),
        ]
    ).validate()
    monkeypatch.setenv("MARL_EDIT_CACHE", str(tmp_path))
    cfg = simulate.Config(
        n=4, seed=0, horizon=20, planner=f"{KEEPS_SPEED}:ConstantSpeed", workers=1, quiet=True
    )
    key = cache_key(cfg.world.value, cfg.n, cfg.seed, cfg.traffic)
    save(scenes, tmp_path / "scenarios" / f"{cfg.world.value}-{key}.scn.safetensors")
    s = simulate.run(cfg)
    assert (s["scenarios"], s["horizon_steps"], s["invalid"]) == (4, 20, 0)
    assert (s["collisions"], s["at_fault_collisions"], s["offroad"]) == (2, 1, 1)
    assert (s["collision_rate"], s["at_fault_collision_rate"], s["offroad_rate"]) == (
        0.5,
        0.25,
        0.25,
    )
    text = simulate.report(s)
    assert "0.500 (2/4), at fault 0.250 (1/4)" in text and "0.250 (1/4)" in text


def test_horizon_is_checked_against_the_traffic_window():
    with pytest.raises(ValueError, match=r"horizon must be in \[1, traffic.future_steps=20\]"):
        simulate.Config(horizon=30, traffic=TrafficConfig(future_steps=20))
    assert simulate.Config(horizon=20, traffic=TrafficConfig(future_steps=20)).horizon == 20


def test_report_names_the_traffic_mode_and_at_fault_collisions():
    s = {
        "world": "merge",
        "scenarios": 2,
        "seed": 0,
        "planner": "idm",
        "traffic": "idm",
        "horizon_steps": 50,
        "collision_rate": 0.5,
        "collisions": 1,
        "at_fault_collision_rate": 0.0,
        "at_fault_collisions": 0,
        "offroad_rate": 0.0,
        "offroad": 0,
        "record_s": 1.0,
        "rollout_s": 0.1,
    }
    text = simulate.report(s)
    assert "idm traffic" in text and "0.500 (1/2), at fault 0.000 (0/2)" in text


def test_reactive_is_idm_traffic_and_cannot_contradict_it():
    assert simulate.Config(reactive=True).traffic_mode is TrafficMode.IDM
    assert simulate.Config(traffic_mode=TrafficMode.REPLAY_IDM).traffic_mode.value == "replay-idm"
    with pytest.raises(ValueError, match="contradicts traffic_mode = replay-idm"):
        simulate.Config(reactive=True, traffic_mode=TrafficMode.REPLAY_IDM)
