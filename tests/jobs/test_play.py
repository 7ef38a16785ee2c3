"""`marl-edit play` through the generic CLI: the JSON summary, determinism, errors, configs."""

import json
from pathlib import Path

import pytest

from marl_edit.cli import JOBS, main
from marl_edit.config import load_config
from marl_edit.edits.base import Op
from marl_edit.jobs import play
from marl_edit.planners import loader
from marl_edit.search.aec import EDITOR_TERMS, RandomEditor, RandomEditorConfig

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
KEYS = {
    "episodes",
    "mean_terms",
    "mean_total",
    "mean_n_safe_before",
    "mean_n_safe_after",
    "collision_rate",
    "at_fault_rate",
    "invalid_episodes",
    "per_episode",
}


def _play_json(capsys, *extra) -> dict:
    argv = ["play", "--episodes", "2", "--seed", "0", "--json", "--quiet", "env.pool_size=3"]
    assert main([*argv, *extra]) == 0
    return json.loads(capsys.readouterr().out)


def test_play_json_has_the_summary_and_is_deterministic(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("MARL_EDIT_CACHE", str(tmp_path))
    first = _play_json(capsys)
    assert KEYS <= first.keys()
    assert first["episodes"] == 2 and len(first["per_episode"]) == 2
    assert set(first["mean_terms"]) == set(EDITOR_TERMS)
    assert 0.0 <= first["collision_rate"] <= 1.0 and first["invalid_episodes"] == 0
    for ep in first["per_episode"]:
        assert ep["edits"] and ep["n_safe_before"] >= 0 and ep["collided"] in (True, False)
        for e in ep["edits"]:
            assert e["op"] in {o.name.lower() for o in Op} and isinstance(e["accepted"], bool)
    assert _play_json(capsys) == first  # same seed -> identical JSON


def test_play_text_report_names_edits_and_drive(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("MARL_EDIT_CACHE", str(tmp_path))
    s = _play_json(capsys)
    text = play.report(s)
    assert text.startswith("highway: 2 episodes, seed 0, editor random, planner idm")
    assert "edit 0:" in text and "n_safe" in text and "collision rate" in text


def test_bad_scenarios_is_one_line_naming_it(capsys):
    assert main(["play", "--scenarios", "motorway", "--episodes", "1"]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "scenarios" in lines[0] and "'motorway'" in lines[0]


@pytest.mark.parametrize(
    "name", ["play", "ablation_m0", "ablation_m1", "ablation_m2", "ablation_m3"]
)
def test_configs_validate(name, capsys):
    path = CONFIGS / f"{name}.yaml"
    cfg = load_config(path, play.Config, [])
    assert isinstance(cfg, play.Config)
    assert main(["check-config", "play", str(path)]) == 0
    assert json.loads(capsys.readouterr().out)["env"]["pool"] == "highway"


def test_ablations_switch_operations_and_terms():
    def env(m):
        return load_config(CONFIGS / f"ablation_m{m}.yaml", play.Config, []).env

    P, A, R, T = Op.PERTURB, Op.ADD, Op.RECONFIGURE, Op.TERMINATE
    assert [env(m).edits.enabled for m in range(4)] == [
        (P, T),
        (P, A, T),
        (P, A, R, T),
        (P, A, R, T),
    ]
    assert [env(m).reward.use_risk for m in range(4)] == [False, False, False, True]
    assert all(env(m).reward.use_plausibility and env(m).reward.use_collision for m in range(4))


def test_play_is_registered():
    assert JOBS["play"].config is play.Config and JOBS["play"].default_config.name == "play.yaml"


def test_random_editor_mostly_picks_valid_actions():
    import numpy as np

    ed = RandomEditor(RandomEditorConfig(p_invalid=0.0), 6, 4, seed=0)
    mask = {"meta": np.array([1, 0, 0, 0, 1]), "agent": np.array([0, 0, 1, 0, 1, 0])}
    acts = [ed(mask) for _ in range(200)]
    assert all(a["meta"] in (0, 4) for a in acts) and all(a["agent"] in (2, 4) for a in acts)
    assert sum(a["meta"] == 0 for a in acts) > 120  # Terminate only with p_terminate


def test_a_raising_planner_makes_invalid_episodes_not_a_crash(tmp_path, monkeypatch):
    from marl_edit.env import EnvConfig
    from marl_edit.planners import IDMPlanner

    class Broken(IDMPlanner):
        def act(self, obs):
            raise RuntimeError("boom")

    monkeypatch.setenv("MARL_EDIT_CACHE", str(tmp_path))
    monkeypatch.setitem(loader.BUILTINS, "idm", Broken)  # a built-in: not wrapped, it raises
    s = play.run(play.Config(episodes=2, quiet=True, env=EnvConfig(pool_size=2)))
    assert s["invalid_episodes"] == 2 and s["collision_rate"] == 0.0
    assert all(r["error"] == "RuntimeError: boom" for r in s["per_episode"])
    assert "INVALID: the planner raised RuntimeError: boom" in play.report(s)


PLUGIN = Path(__file__).resolve().parents[1] / "planners" / "plugins" / "constant.py"


@pytest.mark.parametrize("spec", ["ppo", "il", f"{PLUGIN}:ConstantSpeed"])
def test_play_drives_every_planner_kind(tmp_path, capsys, monkeypatch, spec):
    """The shipped learned planners and a plug-in file drive play's episodes, deterministically."""
    monkeypatch.setenv("MARL_EDIT_CACHE", str(tmp_path))
    first = _play_json(capsys, "--planner", spec)
    assert first["planner"] == spec and first["episodes"] == 2
    assert first["invalid_episodes"] == 0
    assert all(ep["collided"] in (True, False) for ep in first["per_episode"])
    assert _play_json(capsys, "--planner", spec) == first
