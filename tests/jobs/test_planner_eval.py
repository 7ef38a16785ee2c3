"""``marl-edit planner eval`` end to end, with a tiny budget."""

from __future__ import annotations

import json

import pytest

from marl_edit import cli


def test_cli_json_prints_both_simulators(capsys):
    argv = ["planner", "eval", "--planner", "idm", "--sim", "both", "--env", "merge-v0"]
    assert cli.main([*argv, "--episodes", "1", "--seed", "2", "--json"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1
    s = json.loads(out[0])
    assert set(s["sims"]) == {"highway-env", "marl-edit"}
    for m in s["sims"].values():
        assert m["episodes"] == 1 and m["seed"] == 2 and m["env_id"] == "merge-v0"
        lo, hi = m["collision_ci95"]
        assert 0.0 <= lo <= m["collision_rate"] <= hi <= 1.0
    assert s["crash_agreement"] in (0.0, 1.0)


def test_report_is_a_table(capsys):
    assert (
        cli.main(["planner", "eval", "--sim", "marl-edit", "--env", "merge-v0", "--episodes", "1"])
        == 0
    )
    out = capsys.readouterr().out
    rows = out.splitlines()
    assert "collision rate" in rows[1] and len(rows) == 3 and rows[2].startswith("marl-edit")


@pytest.mark.parametrize(
    "argv, match",
    [
        (["--planner", "log"], "no log"),
        (["--episodes", "0"], "episodes"),
        (["--sim", "carla"], "carla"),
    ],
)
def test_bad_requests_fail_with_one_line(argv, match, capsys):
    assert cli.main(["planner", "eval", *argv]) == 2
    err = capsys.readouterr().err
    assert match in err
