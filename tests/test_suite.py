"""``marl_edit.suite``: a suite scenario written is read back as it was; an existing folder is
never overwritten; a header of another format or version, a missing field, or a half-written
folder is refused or skipped by name."""

import json

import pytest
import torch

from marl_edit import suite
from marl_edit.edits.log import EditLog
from marl_edit.sources.synthetic import AgentSpec, make_scenario

ENTRY = {
    "base_id": "b",
    "base_index": 0,
    "planner": "idm",
    "traffic": "replay",
    "collided": False,
    "at_fault": False,
    "invalid": False,
    "first_collision": -1,
    "collided_with": 0,
    "env_config": {},
}


def _final():
    return make_scenario([AgentSpec(0.0, 0.0, speed=20.0), AgentSpec(30.0, 4.0)])


def test_a_written_scenario_reads_back_and_is_never_overwritten(tmp_path):
    log = EditLog(base_id="b").to_json()
    folder = suite.write(tmp_path, suite.folder_name(3, "a/b c"), ENTRY, log, _final())
    assert folder.name == "0003_a-b-c"
    got = suite.read(folder)
    assert got.entry == ENTRY and torch.equal(got.final().agent_xy, _final().agent_xy)
    assert got.log().base_id == "b"
    raw = json.loads((folder / suite.SCENARIO_FILE).read_text())
    assert (raw["format"], raw["version"]) == (suite.FORMAT, suite.VERSION)
    before = (folder / suite.SCENARIO_FILE).read_bytes()
    with pytest.raises(suite.SuiteError, match="exists already"):
        suite.write(tmp_path, folder.name, {**ENTRY, "base_id": "other"}, log, _final())
    assert (folder / suite.SCENARIO_FILE).read_bytes() == before
    assert suite.folders(tmp_path) == [folder] and not list(tmp_path.glob(".*"))


def test_another_version_a_missing_field_and_a_partial_folder(tmp_path):
    log = EditLog(base_id="b").to_json()
    folder = suite.write(tmp_path, "0000_b", ENTRY, log, _final())
    f = folder / suite.SCENARIO_FILE
    data = json.loads(f.read_text())
    f.write_text(json.dumps({**data, "version": 99}))
    with pytest.raises(suite.SuiteError, match=r"scenario.json: field 'version' is 99"):
        suite.read(folder)
    f.write_text(json.dumps({k: v for k, v in data.items() if k != "traffic"}))
    with pytest.raises(suite.SuiteError, match=r"field 'traffic' is missing"):
        suite.read(folder)
    with pytest.raises(suite.SuiteError, match=r"field 'planner' is missing"):
        suite.write(
            tmp_path, "0001_b", {k: v for k, v in ENTRY.items() if k != "planner"}, log, _final()
        )
    assert not (tmp_path / "0001_b").exists()
    partial = tmp_path / ".0002_b.partial"  # a write killed before its rename
    partial.mkdir()
    (partial / suite.SCENARIO_FILE).write_text(json.dumps(data))
    assert suite.folders(tmp_path) == [folder]


def test_a_final_with_nan_is_refused_and_leaves_nothing(tmp_path):
    from marl_edit.scenario import ScenarioError

    bad = _final()
    bad = bad.replace(agent_xy=torch.full_like(bad.agent_xy, float("nan")))
    with pytest.raises(ScenarioError):
        suite.write(tmp_path, "0000_b", ENTRY, EditLog(base_id="b").to_json(), bad)
    assert list(tmp_path.iterdir()) == []


def test_an_entry_off_its_schema_is_refused_on_write_and_on_read(tmp_path):
    """The writer checks what the reader checks (``suite.SCHEMA``): a NaN return is never
    written; one written by hand is refused by name on read."""
    log = EditLog(base_id="b").to_json()
    with pytest.raises(suite.SuiteError, match=r"suite entry 0000_b: field 'return' is nan"):
        suite.write(tmp_path, "0000_b", {**ENTRY, "return": float("nan")}, log, _final())
    assert list(tmp_path.iterdir()) == []
    folder = suite.write(tmp_path, "0000_b", ENTRY, log, _final())
    f = folder / suite.SCENARIO_FILE
    data = json.loads(f.read_text())
    for key, value, expected in (
        ("collided", 0, "true or false"),
        ("base_index", -1, "a whole number >= 0"),
        ("version", True, None),
    ):
        f.write_text(json.dumps({**data, key: value}))
        with pytest.raises(suite.SuiteError, match=rf"scenario.json: field '{key}' is "):
            suite.read(folder)
        if expected:
            with pytest.raises(suite.SuiteError, match=expected):
                suite.read(folder)
