"""The planner loader (``marl_edit.planners.load``) and the plug-in contract (``CheckedPlanner``):
plug-ins written in test files drive, their failures make invalid rows (never exceptions), and
a spec that names no planner is one clear error before any work starts."""

import json
import re
from pathlib import Path

import pytest
import torch

from marl_edit.cli import main
from marl_edit.planners import (
    ActionKind,
    CheckedPlanner,
    IDMPlanner,
    LogFollowingPlanner,
    PlannerSpecError,
    load,
)
from marl_edit.planners.plugin import SAFE_ACCEL
from marl_edit.sim.rollout import rollout

ROOT = Path(__file__).resolve().parents[2]
PLUGINS = Path(__file__).resolve().parent / "plugins"


def spec(name: str) -> str:
    """``file.py:Class`` of a plug-in in tests/planners/plugins (absolute path)."""
    return f"{PLUGINS / name}"


# the `scenarios` fixture: tests/planners/conftest.py


# ------------------------------------------------------------------------------ built-ins
def test_builtin_specs_give_the_builtin_planners_unwrapped():
    assert type(load("idm")) is IDMPlanner and type(load("log")) is LogFollowingPlanner
    assert load("idm") is not load("idm")  # a fresh planner per call


def test_learned_builtins_are_their_planners():
    from marl_edit.planners.ppo import PPOPlanner

    assert type(load("ppo")) is PPOPlanner


def test_builtin_rollout_is_never_invalid(scenarios):
    out = rollout(scenarios, load("idm"), 10)
    assert out.invalid.shape == (4,) and not out.invalid.any()


# ------------------------------------------------------------------------------ good plug-ins
@pytest.mark.parametrize("name", ["constant.py:ConstantSpeed", "brake.py:HardBrake"])
def test_good_plugins_drive_and_stay_valid(scenarios, name):
    planner = load(spec(name))
    assert isinstance(planner, CheckedPlanner) and planner.action_kind is ActionKind.CONTINUOUS
    out = rollout(scenarios, planner, 10)
    assert out.invalid.dtype == torch.bool and not out.invalid.any() and planner.reasons == {}
    accel = out.ego_action[..., 0]
    if name.startswith("constant"):
        assert torch.all(accel == 0) and torch.all(out.ego_action[..., 1] == 0)
    else:
        assert planner.planner.resets == 1  # its two-argument reset was called
        v = out.ego[..., 3]
        assert torch.all(v[:, -1] <= v[:, 0] + 1e-6)  # it brakes


def test_relative_file_spec_from_the_repository_root(monkeypatch):
    monkeypatch.chdir(ROOT)
    assert isinstance(load("tests/planners/plugins/brake.py:HardBrake"), CheckedPlanner)


def test_module_spec_imports_from_sys_path(monkeypatch):
    monkeypatch.syspath_prepend(str(PLUGINS))
    assert isinstance(load("constant:ConstantSpeed"), CheckedPlanner)


# ------------------------------------------------------------------------------ failing plug-ins
def test_nan_rows_are_invalid_and_braked_the_others_valid(scenarios):
    planner = load(spec("nan_rows.py:NaNRows"))
    out = rollout(scenarios, planner, 10)
    assert out.invalid.tolist() == [False, True, False, True]
    assert set(planner.reasons) == {1, 3} and "non-finite" in planner.reasons[1]
    assert torch.isfinite(out.ego_action).all()
    assert torch.all(out.ego_action[1::2, :, 0] <= 0) and torch.all(out.ego_action[0::2, :, 0] == 0)


@pytest.mark.parametrize(
    "name, why",
    [
        ("wrong_shape.py:WrongShape", r"shape \(4, 3\), expected \(4, 2\)"),
        ("raises.py:Raises", "RuntimeError: boom"),
        ("exits.py:ExitOnAct", "act raised SystemExit"),
    ],
)
def test_wrong_shape_or_raising_makes_every_row_invalid_without_an_exception(scenarios, name, why):
    planner = load(spec(name))
    out = rollout(scenarios, planner, 10)
    assert out.invalid.all() and set(planner.reasons) == {0, 1, 2, 3}
    assert all(re.search(why, r) for r in planner.reasons.values())
    assert torch.allclose(out.ego_action[:, 0], torch.tensor([SAFE_ACCEL, 0.0]))  # the hard brake


def test_reset_clears_the_flags_of_the_rows_of_its_mask(scenarios):
    from marl_edit.sim import engine

    planner = load(spec("nan_rows.py:NaNRows"))
    state = engine.reset(scenarios)
    planner.reset(state.scenario, state.geometry)
    planner.act(engine.observe(state))
    assert planner.invalid.tolist() == [False, True, False, True]
    planner.reset(state.scenario, state.geometry, torch.tensor([False, True, False, False]))
    assert planner.invalid.tolist() == [False, False, False, True] and set(planner.reasons) == {3}
    planner.reset(state.scenario, state.geometry)
    assert not planner.invalid.any() and planner.reasons == {}


def test_numpy_actions_take_the_observation_dtype(scenarios):
    from marl_edit.sim import engine

    planner = load(spec("constant.py:ConstantSpeed"))
    state = engine.reset(scenarios)
    planner.reset(state.scenario, state.geometry)
    obs = engine.observe(state)
    act = planner.act(obs)
    assert isinstance(act, torch.Tensor) and act.dtype == obs.ego.dtype and act.shape == (4, 2)


# ------------------------------------------------------------------------------ bad specs
@pytest.mark.parametrize(
    "text, message",
    [
        ("constant.py:Missing", "has no class 'Missing'"),
        ("nowhere.py:X", "no such file"),
        ("malformed.py:NoAct", "has no callable act"),
        ("malformed.py:NeedsArgs", r"NeedsArgs\(\) cannot be constructed without arguments"),
        ("malformed.py:BadKind", "action_kind must be an ActionKind"),
    ],
)
def test_a_file_spec_that_names_no_planner_is_one_clear_error(text, message):
    s = spec(text)
    with pytest.raises(PlannerSpecError, match=message) as e:
        load(s)
    assert str(e.value).startswith(f"planner {s!r}: ")


@pytest.mark.parametrize(
    "text, message",
    [
        ("no.such.module:X", "no module named 'no.such.module'"),
        ("marl_edit.planners.idm:Nope", "has no class 'Nope'"),
        ("marl_edit.sim.idm:with_obstacles", "is not a class"),
        ("teleport", "not a built-in planner"),
        ("", "expected idm | log"),
    ],
)
def test_a_module_or_unknown_spec_is_one_clear_error(text, message):
    with pytest.raises(PlannerSpecError, match=message):
        load(text)


def test_a_bad_spec_is_a_config_error_on_every_job():
    from marl_edit.config import ConfigError
    from marl_edit.jobs import generate, play, simulate, train

    for cfg in (play.Config, train.Config, generate.Config, simulate.Config):
        with pytest.raises(ConfigError, match="planner 'no.such.module:X': no module named"):
            cfg(planner="no.such.module:X")
    assert generate.Config().planner is None  # the checkpoint's planner


# ------------------------------------------------------------------------------ jobs
def _play(capsys, planner: str) -> dict:
    argv = ["play", "--planner", planner, "--episodes", "2", "--json", "--quiet", "env.pool_size=2"]
    assert main(argv) == 0
    return json.loads(capsys.readouterr().out)


def test_play_drives_with_a_plugin_and_counts_a_failing_one_invalid(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("MARL_EDIT_CACHE", str(tmp_path))
    monkeypatch.chdir(ROOT)
    s = _play(capsys, "tests/planners/plugins/brake.py:HardBrake")
    assert (
        s["planner"] == "tests/planners/plugins/brake.py:HardBrake" and s["invalid_episodes"] == 0
    )
    s = _play(capsys, "tests/planners/plugins/raises.py:Raises")
    assert s["invalid_episodes"] == 2 and s["collision_rate"] == 0.0
    assert all("RuntimeError: boom" in r["invalid_reason"] for r in s["per_episode"])


def test_play_with_a_bad_spec_is_one_line_and_exit_2(capsys):
    assert main(["play", "--planner", "no.such.module:X", "--episodes", "1", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no.such.module:X" in err[0]


def test_a_plugin_that_exits_in_reset_makes_its_rows_invalid(scenarios):
    planner = load(spec("exits.py:ExitOnReset"))
    out = rollout(scenarios, planner, 10)
    assert out.invalid.all()
    assert all("reset raised SystemExit: 3" in r for r in planner.reasons.values())


@pytest.mark.parametrize(
    "name, why",
    [("exit_at_import.py:Never", "raised SystemExit: 5"), ("exits.py:ExitOnInit", "SystemExit")],
)
def test_a_plugin_that_exits_while_loading_is_one_line_and_exit_2(capsys, name, why):
    """``sys.exit()`` at import or in ``__init__`` is the plug-in's failure: one line naming the
    spec and exit code 2, not the plug-in's own exit code (and never 0)."""
    with pytest.raises(PlannerSpecError, match=why):
        load(spec(name))
    assert main(["stress", "--planner", spec(name), "--episodes", "1", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and name.split(":")[0] in err[0] and "SystemExit" in err[0]


def test_a_plugin_that_exits_in_act_makes_every_stress_episode_invalid(tmp_path, capsys):
    """``sys.exit(0)`` in ``act`` used to end ``marl-edit stress`` silently with exit code 0, no
    report and an empty suite; now every drive is invalid and the report says so."""
    out = tmp_path / "s"
    args = ["stress", "--planner", spec("exits.py:ExitOnAct"), "--episodes", "4"]
    args += ["--num-envs", "4", "--pool-size", "4", "--out", str(out), "--quiet", "--json"]
    assert main(args) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["invalid_episodes"] == 4 and s["base"]["invalid"] == 4
    assert s["stressed"]["valid"] == 0 and (out / "report.json").is_file()


def test_a_plugin_writing_into_its_observation_is_judged_on_the_real_scene():
    """A plug-in gets its own copies of the scene and the step's state: one that blanks every
    agent in them and moves the AV's history drives to the same outcome as the same driving
    without the writes (a front collision with the stopped car ahead at step 12)."""
    from marl_edit.sources.synthetic import AgentSpec, make_scenario

    scene = make_scenario([AgentSpec(0.0, 0.0, speed=20.0), AgentSpec(30.0, 0.0)], steps=31)
    before = scene.agent_valid.clone(), scene.agent_xy.clone()
    honest = rollout(scene, load(spec("constant.py:ConstantSpeed")), 20)
    planner = load(spec("mutates.py:MutatesScene"))
    writes = rollout(scene, planner, 20)
    assert bool(honest.collided[0]) and int(honest.first_collision[0]) == 12
    for f in ("collided", "collided_at_fault", "first_collision", "collided_with", "contact"):
        assert torch.equal(getattr(writes, f), getattr(honest, f)), f
    assert torch.equal(writes.agent_state, honest.agent_state) and not writes.invalid.any()
    assert torch.equal(scene.agent_valid, before[0]) and torch.equal(scene.agent_xy, before[1])
