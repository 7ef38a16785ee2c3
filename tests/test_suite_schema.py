"""Suite files that do not check are refused by name (issue 26, items 6 and 9).

One real suite (``marl-edit stress`` with a planner that speeds up and never steers, so its
episodes collide) is built once; each case below copies one of its scenarios and spoils one
field of ``scenario.json``, ``edit_log.json`` or ``final.scn.safetensors``. The copies and an
untouched one go into one suite that ``python -m marl_edit.cli replay`` re-drives once: it exits
1, prints no traceback, gives one ``REFUSED`` line per spoiled copy naming its file, field and
value, and still replays the untouched copy exactly.
"""

import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from marl_edit import suite
from marl_edit.cli import main
from marl_edit.edits.base import Op
from marl_edit.edits.latent import LATENT_OP
from marl_edit.edits.log import EditLog, EditRecord, replay
from marl_edit.errors import InputError
from marl_edit.jobs import replay as replay_job
from marl_edit.sources.synthetic import AgentSpec, make_scenario
from marl_edit.testing.corruption import with_entry

ROOT = Path(__file__).resolve().parents[1]
SPEEDING = f"{ROOT / 'tests' / 'planners' / 'plugins' / 'speeding.py'}:Speeding"
K = "K"
"""Stands for the index of the scenario's first accepted Perturb / Reconfigure record."""
POINTER_OPS = (Op.PERTURB, Op.RECONFIGURE, LATENT_OP)
"""The ops whose accepted edit names an agent slot >= 1."""


def _log(key: str, value):
    return ("edit_log.json", key, value)


def _scn(key: str, value):
    return ("scenario.json", key, value)


DROP = object()
"""A value that removes the key instead."""
CASES = {
    # edit_log.json: record K, accepted, of an op that points at an agent
    "op-99": (_log(f"edits.{K}.op", 99), "edits[K].op"),
    "agent-1e30": (_log(f"edits.{K}.agent", 1e30), "edits[K].agent"),
    "agent-huge-int": (_log(f"edits.{K}.agent", 10**30), "edits[K].agent"),
    "agent-minus-1": (_log(f"edits.{K}.agent", -1), "edits[K].agent"),
    "agent-2.5": (_log(f"edits.{K}.agent", 2.5), "edits[K].agent"),
    "agent-past-slots": (_log(f"edits.{K}.agent", 99), "edits[K].agent"),
    "param-json-nan": (_log(f"edits.{K}.params.0", math.nan), "edits[K].params[0]"),
    "param-nan-accepted": (_log(f"edits.{K}.params.0", "nan"), "edits[K].params[0]"),
    "param-string": (_log(f"edits.{K}.params.0", "abc"), "edits[K].params[0]"),
    "param-out-of-range": (_log(f"edits.{K}.params.0", 1e30), "edits[K].params[0]"),
    "params-missing": (_log(f"edits.{K}.params", DROP), "edits[K].params"),
    "params-short": (_log(f"edits.{K}.params", [0.1, 0.2, 0.3]), "edits[K].params"),
    "params-huge": (_log(f"edits.{K}.params", [0.0] * 100_000), "edits[K].params"),
    "seed-past-int64": (_log(f"edits.{K}.seed", 2**70), "edits[K].seed"),
    "reason-99": (_log(f"edits.{K}.reason", 99), "edits[K].reason"),
    "accepted-string": (_log(f"edits.{K}.accepted", "no"), "edits[K].accepted"),
    "accepted-flipped": (_log(f"edits.{K}.accepted", False), "edits[K].accepted"),
    "rewards-list": (_log(f"edits.{K}.rewards", [1]), "edits[K].rewards"),
    "record-number": (_log(f"edits.{K}", 5), "edits[K]"),
    "too-many-records": (_log("edits", "MANY"), "edits"),
    "log-base-id": (_log("base_id", "another base"), "base_id"),
    # scenario.json
    "base-index-999999": (_scn("base_index", 999999), "base_index"),
    "base-index-minus-1": (_scn("base_index", -1), "base_index"),
    "base-index-1.5": (_scn("base_index", 1.5), "base_index"),
    "base-index-string": (_scn("base_index", "3"), "base_index"),
    "base-index-nan": (_scn("base_index", math.nan), "base_index"),
    "base-index-true": (_scn("base_index", True), "base_index"),
    "traffic-missing": (_scn("traffic", DROP), "traffic"),
    "env-config-missing": (_scn("env_config", DROP), "env_config"),
    "base-id-number": (_scn("base_id", 5), "base_id"),
    "planner-number": (_scn("planner", 5), "planner"),
    "planner-unknown": (_scn("planner", "no-such-planner"), "planner"),
    "traffic-number": (_scn("traffic", 5), "traffic"),
    "traffic-unknown": (_scn("traffic", "bogus"), "traffic"),
    "collided-string": (_scn("collided", "yes"), "collided"),
    "at-fault-int": (_scn("at_fault", 1), "at_fault"),
    "invalid-null": (_scn("invalid", None), "invalid"),
    "first-collision-string": (_scn("first_collision", "3"), "first_collision"),
    "first-collision-minus-7": (_scn("first_collision", -7), "first_collision"),
    "collided-with-1.5": (_scn("collided_with", 1.5), "collided_with"),
    "env-config-list": (_scn("env_config", []), "env_config"),
    "env-config-nan": (_scn("env_config.pool_size", math.nan), "env_config.pool_size"),
    "env-config-unknown-key": (_scn("env_config.bogus", 1), "env_config.bogus"),
    "env-config-max-agents": (_scn("env_config.max_agents", 4), "env_config.max_agents"),
    "return-nan": (_scn("return", math.nan), "return"),
    "return-inf": (_scn("return", math.inf), "return"),
    "n-safe-string": (_scn("n_safe_before", "x"), "n_safe_before"),
    "extra-field-nan": (_scn("extra", [1.0, math.nan]), "extra[1]"),
    "recording-number": (_scn("recording", 5), "recording"),
    "version-2": (_scn("version", 2), "version"),
    "version-string": (_scn("version", "1"), "version"),
    "format-other": (_scn("format", "other"), "format"),
    # final.scn.safetensors
    "final-nan": (("final.scn.safetensors", "agent_xy", math.nan), "agent_xy"),
    "final-truncated": (("final.scn.safetensors", "bytes", "truncated"), None),
    "final-missing": (("final.scn.safetensors", "bytes", DROP), None),
}
"""Case -> ((file, dotted key, bad value), the field its line must name; None: the file)."""


def _first_pointer_record(folder: Path) -> int:
    edits = json.loads((folder / suite.LOG_FILE).read_text())["edits"]
    return next(i for i, e in enumerate(edits) if e["accepted"] and e["op"] in POINTER_OPS)


def _spoil(folder: Path, file: str, key: str, value) -> None:
    path = folder / file
    if file == suite.FINAL_FILE:
        if key == "bytes":
            if value is DROP:
                path.unlink()
            else:
                path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
            return
        from safetensors import safe_open
        from safetensors.torch import load_file, save_file

        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata()
        tensors = load_file(str(path))
        real = tuple(tensors["agent_valid"].nonzero()[0].tolist())  # a step that is not padding
        tensors[key][real][0] = value
        save_file(tensors, str(path), meta)
        return
    data = json.loads(path.read_text())
    key = key.replace(K, str(_first_pointer_record(folder)))
    if value == "MANY":
        data["edits"] = data["edits"] * 1000  # more than edits.log.MAX_RECORDS
    elif value is DROP:
        *head, last = key.split(".")
        d = data
        for part in head:
            d = d[int(part)] if isinstance(d, list) else d[part]
        del d[int(last) if isinstance(d, list) else last]
    else:
        data = with_entry(data, key, value)
    path.write_text(json.dumps(data, indent=1))  # NaN and Infinity as Python writes them


@pytest.fixture(scope="module")
def source(tmp_path_factory, stress_suite):
    """A real suite of the cheapest stress run with collisions: (its first scenario folder).
    Four bases, not the editor's 64: a cold scenario cache (CI's) generates the pool, 2 s a
    scene; 4 episodes on them give a suite scenario."""
    out = stress_suite(
        tmp_path_factory.mktemp("stress") / "run", SPEEDING, episodes=4, pool_size=4, num_envs=2
    )
    folders = sorted((out / "suite").iterdir())
    assert folders, "the seeded run collides"
    return folders[0]


@pytest.fixture(scope="module")
def spoiled(source, tmp_path_factory):
    """One suite of every case's copy and an untouched one, replayed once by the real CLI:
    (suite folder, exit code, summary, stderr lines)."""
    root = tmp_path_factory.mktemp("spoiled") / "suite"
    root.mkdir()
    shutil.copytree(source, root / "0000_untouched")
    for i, (name, ((file, key, value), _)) in enumerate(CASES.items(), start=1):
        folder = root / f"{i:04d}_{name}"
        shutil.copytree(source, folder)
        _spoil(folder, file, key, value)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "marl_edit.cli", "replay", str(root), "--json"]
    got = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=ROOT, timeout=600)
    assert "Traceback" not in got.stderr, got.stderr[-3000:]
    return root, got.returncode, json.loads(got.stdout), got.stderr.strip().splitlines()


def test_the_replay_exits_1_with_one_line_per_spoiled_scenario(spoiled):
    _, code, summary, lines = spoiled
    assert code == 1
    assert all(line.startswith("marl-edit replay: REFUSED ") for line in lines), lines
    assert len(lines) == len(CASES) == len(summary["refused"])
    assert summary["scenarios"] == len(CASES) + 1 and summary["all_reproduced"] is False


@pytest.mark.parametrize("case", list(CASES))
def test_each_spoiled_file_is_named_with_its_field(spoiled, source, case):
    root, _, summary, lines = spoiled
    (file, _, value), field = CASES[case]
    name = f"{list(CASES).index(case) + 1:04d}_{case}"
    mine = [line for line in lines if f" REFUSED {name}: " in line]
    assert len(mine) == 1, lines
    line = mine[0]
    assert f"{root / name / file}: " in line
    if field is not None:
        field = field.replace(K, str(_first_pointer_record(source)))
        assert f"'{field}'" in line or f" {field}:" in line, line
    assert len(line) < 600  # a huge value is cut (errors.short_repr)
    assert {r["scenario"]: r["error"] for r in summary["refused"]}[name] in line


def test_the_untouched_scenario_still_replays_exactly(spoiled):
    _, _, summary, _ = spoiled
    (row,) = summary["rows"]
    assert row["scenario"] == "0000_untouched"
    assert row["reproduced"] is True and row["log_replays"] is True
    assert summary["logs_replay"] == summary["logs_checked"] == 1
    text = replay_job.report(summary).splitlines()
    assert text[0].startswith("0000_untouched: ") and "reproduced; edit log replays" in text[0]
    assert sum(": REFUSED: " in t for t in text) == len(CASES)
    assert f"({len(CASES)} refused)" in text[-1]


def test_one_spoiled_scenario_folder_is_one_line_and_exit_1(source, tmp_path, capsys):
    bad = tmp_path / source.name
    shutil.copytree(source, bad)
    _spoil(bad, suite.SCENARIO_FILE, "base_index", "3")
    capsys.readouterr()
    assert main(["replay", str(bad)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        f"marl-edit replay: REFUSED {bad.name}: {bad / suite.SCENARIO_FILE}: field 'base_index' "
        "is '3', expected a whole number"
    ]


# ------------------------------------------------------------------ the readers on their own
def _scene():
    return make_scenario([AgentSpec(0.0, 0.0, speed=20.0), AgentSpec(30.0, 4.0)])


def _record(**kw) -> dict:
    d = {"op": 0, "agent": 1, "params": [0.0] * 11, "seed": 5, "accepted": True, "reason": 0}
    return {**d, **kw}


def _log_text(*records: dict) -> str:
    doc = {"format": "marl-edit/edit-log", "version": 1, "base_id": "b", "edits": list(records)}
    return json.dumps(doc)


def test_a_nan_parameter_is_refused_in_an_accepted_edit_and_kept_in_a_rejected_one():
    bad = _log_text(_record(params=["nan"] + [0.0] * 10))
    with pytest.raises(InputError, match=r"field 'edits\[0\]\.params\[0\]' is nan in an accepted"):
        EditLog.from_json(bad, "f.json")
    # a rejected edit keeps what the editor chose, NaN included (the writer's own form)
    kept = _log_text(_record(params=["nan"] + [0.0] * 10, accepted=False, reason=2))
    (rec,) = EditLog.from_json(kept, "f.json").records
    assert math.isnan(rec.params[0]) and rec.reason == 2
    with pytest.raises(InputError, match=r"field 'edits\[0\]\.agent' is 2, expected a whole"):
        EditLog.from_json(_log_text(_record(agent=2)), "f.json", n_agents=2)


def test_replaying_a_record_that_cannot_be_applied_names_it():
    """Records built in code, not read: ``replay`` checks them against the scene first."""
    base = _scene()
    for field, rec in (
        ("op", EditRecord(99, 1, (0.0,) * 11, 5, False, 3)),
        ("agent", EditRecord(0, 10**30, (0.0,) * 11, 5, False, 3)),
        ("seed", EditRecord(0, 1, (0.0,) * 11, 2**70, False, 3)),
    ):
        with pytest.raises(InputError, match=rf"^log\.json: field 'edits\[0\]\.{field}' is "):
            replay(base, EditLog("b", (rec,)), where="log.json")
