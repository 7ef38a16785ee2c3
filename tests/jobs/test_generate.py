"""marl-edit generate: a trained editor's suite is written per scenario and every edit log
replays its final scenario bit for bit; recordings of the collided episodes; nothing is
overwritten."""

import json
from pathlib import Path

import pytest
import torch

from marl_edit.cli import main
from marl_edit.edits.log import EditLog, replay
from marl_edit.env import EnvConfig, load_pool
from marl_edit.models import editor_weights
from marl_edit.record import read_recording
from marl_edit.scenario import io as scenario_io
from marl_edit.scenario.scenario import FIELDS


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    out = tmp_path_factory.mktemp("train")
    assert main(["train", "--config", "configs/editor_ci.yaml", f"output={out}", "--json"]) == 0
    return out / "editor.pt"


def test_suite_replays_bit_for_bit_and_summarises(checkpoint, tmp_path, capsys):
    out = tmp_path / "gen"
    argv = ["generate", "--checkpoint", str(checkpoint), "--n", "10", "--out", str(out)]
    assert main([*argv, "--json", "--quiet", "recording.mode=every"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["n"] == 10 and 0.0 <= s["collision_rate"] <= 1.0
    folders = sorted((out / "suite").iterdir())
    assert len(folders) == 10
    ck = editor_weights.load(checkpoint)
    pool = load_pool(EnvConfig(**{k: ck["env"][k] for k in ("pool", "pool_size", "pool_seed")}))
    for f in folders:
        info = json.loads((f / "scenario.json").read_text())
        log = EditLog.from_json((f / "edit_log.json").read_text())
        final = scenario_io.load(f / "final.scn.safetensors")
        base = pool.scenarios.index([info["base_index"]])
        assert log.base_id == info["base_id"] == base.scenario_id[0]
        again = replay(base, log)
        assert all(torch.equal(getattr(again, k), getattr(final, k)) for k in FIELDS)
        rec = read_recording(info["recording"])
        assert rec.scenario_id == info["base_id"] and rec.outcome.collided == info["collided"]
    assert json.loads((out / "summary.json").read_text())["n"] == 10
    # the same seed gives the same suite; an existing suite is never overwritten
    assert main([*argv, "--quiet"]) == 2
    assert "exists already" in capsys.readouterr().err


def test_greedy_is_deterministic_across_runs(checkpoint, tmp_path, capsys):
    logs = []
    for name in ("a", "b"):
        out = tmp_path / name
        argv = ["generate", "--checkpoint", str(checkpoint), "--n", "4", "--out", str(out)]
        assert main([*argv, "--greedy", "--quiet", "--json"]) == 0
        capsys.readouterr()
        logs.append([(f / "edit_log.json").read_text() for f in sorted((out / "suite").iterdir())])
    assert logs[0] == logs[1]


def test_missing_checkpoint_is_one_line(tmp_path, capsys):
    argv = ["generate", "--checkpoint", str(tmp_path / "no.pt"), "--out", str(tmp_path / "o")]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no.pt" in err[0]


def test_a_failing_plugin_planner_counts_invalid_episodes_apart(checkpoint, tmp_path, capsys):
    plugin = Path(__file__).resolve().parents[1] / "planners" / "plugins" / "raises.py"
    out = tmp_path / "gen"
    argv = ["generate", "--checkpoint", str(checkpoint), "--planner", f"{plugin}:Raises"]
    argv += ["--n", "4", "--out", str(out), "--quiet", "--json", "recording.mode=every"]
    assert main(argv) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["n"] == 4 and s["invalid_episodes"] == 4 and s["planner"] == f"{plugin}:Raises"
    assert s["collision_rate"] == 0.0 and s["at_fault_rate"] == 0.0
    for f in sorted((out / "suite").iterdir()):
        info = json.loads((f / "scenario.json").read_text())
        assert info["invalid"] and not info["collided"]


# ------------------------------------------------------------------------------ replay
PLUGINS = Path(__file__).resolve().parents[1] / "planners" / "plugins"


@pytest.fixture(scope="module")
def crash_suite(checkpoint, tmp_path_factory):
    """A suite against a planner that speeds up and never steers (collisions to reproduce)."""
    out = tmp_path_factory.mktemp("crash")
    spec = f"{PLUGINS / 'speeding.py'}:Speeding"
    argv = ["generate", "--checkpoint", str(checkpoint), "--n", "12", "--out", str(out)]
    assert main([*argv, "--quiet", "--planner", spec, "recording.mode=collisions"]) == 0
    return out


def test_replay_reproduces_every_suite_outcome_exactly(crash_suite, capsys):
    assert main(["replay", str(crash_suite), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["scenarios"] == s["compared"] == 12 and s["all_reproduced"] is True
    assert s["logs_replay"] == s["logs_checked"] == 12
    assert s["collisions"] >= 1  # collisions are among what is reproduced
    for r in s["rows"]:
        assert r["replayed"] == r["recorded"] and r["reproduced"] is True


def test_replay_of_one_scenario_with_another_planner_is_reported_not_compared(crash_suite, capsys):
    one = sorted((crash_suite / "suite").iterdir())[0]
    assert main(["replay", str(one), "--planner", "idm", "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["scenarios"] == 1 and s["compared"] == 0 and s["rows"][0]["reproduced"] is None


def test_replay_catches_a_changed_outcome_or_scenario(crash_suite, tmp_path, capsys):
    import shutil

    one = sorted((crash_suite / "suite").iterdir())[0]
    bad = tmp_path / one.name
    shutil.copytree(one, bad)
    info = json.loads((bad / "scenario.json").read_text())
    info["first_collision"] = 999
    (bad / "scenario.json").write_text(json.dumps(info))
    final = scenario_io.load(bad / "final.scn.safetensors")
    moved = final.replace(agent_xy=final.agent_xy + 0.5)
    scenario_io.save(moved, bad / "final.scn.safetensors")
    assert main(["replay", str(bad), "--json"]) == 1  # a check that fails is not a success
    got = capsys.readouterr()
    r = json.loads(got.out)["rows"][0]
    assert r["reproduced"] is False and r["log_replays"] is False
    assert any(d.startswith("first_collision: 999 -> ") for d in r["differs"])
    err = got.err.strip().splitlines()  # one line naming the scenario and what differs
    assert len(err) == 1 and bad.name in err[0] and "first_collision: 999 -> " in err[0]
    assert "edit_log: does not replay" in err[0]
    del info["traffic"]
    (bad / "scenario.json").write_text(json.dumps(info))
    assert main(["replay", str(bad)]) == 1  # refused, named (tests/test_suite_schema.py)
    assert "field 'traffic' is missing" in capsys.readouterr().err
