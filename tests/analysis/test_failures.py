"""One failure taken apart (``analysis.failures``) and a suite analysed (``analysis.suite``):
ddmin finds 1-minimal subsets; on a real stress suite every failure gets its mode, its primary
adversary and the edits that made it, and its minimal log replays (B = 1, bit for bit on every
replay) to a failure of the same mode and fault."""

import itertools
import json
from pathlib import Path

import pytest
import torch

from marl_edit.analysis import classify
from marl_edit.analysis.failures import ddmin
from marl_edit.analysis.suite import analyze_suite, load_case, markdown
from marl_edit.cli import main
from marl_edit.edits.log import EditLog, replay
from marl_edit.scenario.scenario import FIELDS
from marl_edit.sim import rollout

ROOT = Path(__file__).resolve().parents[2]
SPEEDING = f"{ROOT / 'tests' / 'planners' / 'plugins' / 'speeding.py'}:Speeding"


@pytest.mark.parametrize("needed", [(2, 5), (0,), (7,), (1, 3, 4, 6), ()])
def test_ddmin_finds_the_one_minimal_subset(needed):
    """fails(s) = every needed element is in s: the only 1-minimal subset is ``needed``; each
    call tests a batch, and far fewer batches run than the 2^8 subsets."""
    seen = []

    def fails(batch):
        seen.append(len(batch))
        return [set(needed) <= set(s) for s in batch]

    got, calls = ddmin(8, fails)
    assert sorted(got) == sorted(needed) and calls == len(seen) <= 12


def test_ddmin_result_is_one_minimal_for_an_or_of_two_pairs():
    """fails(s) = {1, 2} in s or {5, 6} in s: either pair is 1-minimal (no single element of
    it fails alone)."""

    def fails(batch):
        return [{1, 2} <= set(s) or {5, 6} <= set(s) for s in batch]

    got, _ = ddmin(8, fails)
    assert got in ([1, 2], [5, 6])
    assert not any(fails([[x for x in got if x != y]])[0] for y in got)


@pytest.fixture(scope="module")
def suite_dir(tmp_path_factory, stress_suite):
    """A real suite: ``marl-edit stress`` with a planner that speeds up and never steers."""
    out = tmp_path_factory.mktemp("stress") / "run"
    stress_suite(out, SPEEDING, episodes=6, pool_size=4, num_envs=3)
    assert any((out / "suite").iterdir()), "the seeded run collides"
    return out


def test_every_failure_of_a_suite_is_classified_attributed_and_minimised(suite_dir):
    s = analyze_suite(suite_dir)
    assert s["scenarios"] and not s["refused"]
    assert sum(m["count"] for m in s["modes"]) == len(s["scenarios"])
    pools, planners = {}, {}
    for r in s["scenarios"]:
        assert r["mode"] != "none" and r["party"]["kind"] in ("agent", "region")
        assert set(r["minimal"]) <= set(r["applied"]) and set(r["necessary"]) <= set(r["applied"])
        assert set(r["party"]["made_by"]) <= set(r["applied"])
        info, base, log, final, planner, env_cfg = load_case(
            suite_dir / "suite" / r["scenario"], pools, planners
        )
        assert info["at_fault"] == r["at_fault"]
        minimal = EditLog.from_json(r["minimal_log"], n_agents=base.num_agents)
        assert len(minimal.records) == len(r["minimal"])
        a, b = (replay(base, minimal, env_cfg.edits) for _ in range(2))
        assert all(torch.equal(getattr(a, k), getattr(b, k)) for k in FIELDS)
        d = rollout(a, planner, traffic=info["traffic"])
        assert bool(d.collided[0]) and bool(d.collided_at_fault[0]) == r["at_fault"]
        assert classify(a, d).labels() == [r["mode"]]
        # 1-minimal: without any one of its edits the sub-log loses the failure
        assert r["rollout_calls"] >= 1 and r["drives"] >= r["rollout_calls"]
    text = markdown(s)
    assert "| mode | failures |" in text and s["modes"][0]["mode"] in text
    json.dumps(s, allow_nan=False)  # plain JSON


def test_the_minimal_log_loses_the_failure_without_any_one_of_its_edits(suite_dir):
    from marl_edit.analysis.failures import replay_subsets

    s = analyze_suite(suite_dir)
    pools, planners = {}, {}
    checked = 0
    for r in s["scenarios"]:
        if len(r["minimal"]) < 2:
            continue
        info, base, log, _, planner, env_cfg = load_case(
            suite_dir / "suite" / r["scenario"], pools, planners
        )
        subsets = [list(c) for c in itertools.combinations(r["minimal"], len(r["minimal"]) - 1)]
        scenes, _ = replay_subsets(base, log, subsets, env_cfg.edits)
        d = rollout(scenes, planner, traffic=info["traffic"])
        m = classify(scenes, d)
        same = d.collided & (d.collided_at_fault == r["at_fault"])
        same = same & torch.tensor([lab == r["mode"] for lab in m.labels()])
        assert not same.any(), r["scenario"]
        checked += 1
    assert checked or all(len(r["minimal"]) < 2 for r in s["scenarios"])


def test_analyze_writes_its_files_and_explain_tells_the_story(suite_dir, tmp_path, capsys):
    out = tmp_path / "a"
    assert main(["analyze", str(suite_dir), "--out", str(out), "--quiet", "--json"]) == 0
    s = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    saved = json.loads((out / "analysis.json").read_text())
    assert saved["modes"] == s["modes"] and len(saved["scenarios"]) == len(s["scenarios"])
    md = (out / "analysis.md").read_text()
    for r in saved["scenarios"]:
        text = (out / "minimal" / f"{r['scenario']}.edit_log.json").read_text()
        assert EditLog.from_json(text).to_json() == r["minimal_log"]
        assert f"{r['scenario']}: {r['mode']}" in md
    # explain: on the spot (no analysis beside the suite) names the mode, the adversary, the
    # minimal edits with their effects in units, and the cost
    first = saved["scenarios"][0]
    assert main(["explain", str(suite_dir / "suite" / first["scenario"])]) == 0
    story = capsys.readouterr().out
    assert f"{first['mode']} - " in story and "Primary adversary" in story
    assert "analysed now" in story and "batched planner rollouts" in story
    assert all(f"edit {i}:" in story for i in first["minimal"])
    assert " m/s" in story and " m ahead" in story
    # run again into its own folder: allowed; into a folder it did not make: refused
    assert main(["analyze", str(suite_dir), "--out", str(out), "--quiet", "--json"]) == 0
    foreign = tmp_path / "b"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    capsys.readouterr()
    assert main(["analyze", str(suite_dir), "--out", str(foreign), "--quiet"]) == 2
    assert "did not make" in capsys.readouterr().err and (foreign / "notes.txt").exists()


def test_the_story_of_an_obstacle_failure_names_the_region_and_its_box():
    """A static failure's story: the region hit, the Undrivable edit's box in metres and where
    it stood relative to the AV, the fault rule for a static obstacle, the counterfactuals."""
    from marl_edit.analysis.story import story

    row = {
        "scenario": "0007_base",
        "mode": "static_in_path",
        "at_fault": True,
        "contact": "front",
        "dt": 0.1,
        "evidence": {
            "contact_step": 24,
            "av_speed": 15.0,
            "party_speed": 0.0,
            "static": True,
            "av_lateral": 0.0,
            "party_lateral": 0.0,
            "lateral_closing": 0.0,
            "yaw_at_contact": 0.0,
        },
        "party": {"kind": "region", "index": 0, "made_by": [2]},
        "applied": [0, 2],
        "necessary": [2],
        "minimal": [2],
        "counterfactuals": {"without_party": False, "harder_braking": False, "lane_keeping": None},
        "edit_effects": {
            "0": {"op": "perturb", "agent": 3, "added": False, "speed_now_mps": [20.0, 20.0],
                  "max_shift_m": 2.0, "min_future_speed_mps": [19.0, 12.0], "at_m": [30.0, 4.0]},
            "2": {"op": "undrivable", "region": 0, "size_m": [4.5, 2.0], "at_m": [40.0, 0.0]},
        },
        "rollout_calls": 6,
        "drives": 9,
    }  # fmt: skip
    text = story(row)
    assert "static_in_path - the AV ran into a static obstacle in its lane." in text
    assert "hit undrivable region 0" in text and "drove into a static obstacle" in text
    assert "edit 2: undrivable region 0, 4.5 x 2.0 m, +40.0 m ahead" in text
    assert "edit 0:" not in text  # only the minimal edits are told
    assert "without undrivable region 0: no failure" in text
    assert "braking twice as hard: no failure" in text and "kept in its lane" not in text
    assert "At 2.4 s after t_now" in text


def test_one_failure_alone_is_taken_apart_as_in_its_suites_batch(suite_dir):
    """``analyze`` of one case gives the row its suite's batch gave (rows are independent)."""
    from marl_edit.analysis.failures import analyze

    s = analyze_suite(suite_dir)
    r = s["scenarios"][0]
    info, base, log, final, planner, env_cfg = load_case(
        suite_dir / "suite" / r["scenario"], {}, {}
    )
    a = analyze(base, log, final, planner, info["traffic"], env_cfg.edits)
    assert a.mode.label == r["mode"] and a.minimal == r["minimal"]
    assert a.necessary == r["necessary"] and a.counterfactuals == r["counterfactuals"]
    assert a.party == r["party"] and a.log_replays
