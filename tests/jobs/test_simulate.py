"""The simulate job in-process: summary fields, its text report, and the device check."""

import pytest

from marl_edit.jobs import simulate
from marl_edit.sim.traffic import TrafficMode
from marl_edit.sources.highway import TrafficConfig


def test_run_returns_the_summary(tmp_path, monkeypatch):
    monkeypatch.setenv("MARL_EDIT_CACHE", str(tmp_path))
    cfg = simulate.Config(
        n=1,
        seed=2,
        horizon=10,
        workers=1,
        cache=False,
        quiet=True,
        traffic=TrafficConfig(n_agents=6, vehicles_count=(6, 8)),
    )
    s = simulate.run(cfg)
    assert s["scenarios"] == 1 and s["horizon_steps"] == 10 and s["world"] == "highway"
    assert s["collisions"] in (0, 1) and s["offroad"] in (0, 1)
    assert not (tmp_path / "scenarios").exists()  # cache = False writes nothing
    text = simulate.report(s)
    assert text.startswith("highway: 1 scenarios, seed 2, planner idm, replay traffic, 10 steps")
    assert "collision rate" in text and "off-road rate" in text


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
