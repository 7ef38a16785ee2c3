"""The episode recorder: a real highway episode written to .rrd and read back with rerun's reader."""

import numpy as np
import pytest
import torch
from highway_episode import meta_of, write
from rerun.chunk import RrdReader

from marl_edit.edits.base import Op, Reason
from marl_edit.env.core import TERMS
from marl_edit.errors import InputError
from marl_edit.geometry.boxes import box_corners
from marl_edit.record import (
    EpisodeRecorder,
    RecordingPolicy,
    RecordMode,
    default_folder,
    read_recording,
    read_rows,
    recording_name,
)
from marl_edit.record import palette as C
from marl_edit.record.recorder import TIMELINES


def _file(folder, episode):
    (path,) = folder.glob(f"*_ep{episode:04d}_*.rrd")
    return path


def test_entities_edits_rewards_and_anchors_read_back(folder, episodes):
    ep = episodes[0]
    rows = read_rows(_file(folder, 0))
    for entity in (
        "meta",
        "outcome",
        "edits",
        "world/lanes",
        "world/regions",
        "world/av",
        "world/av/rollout",
        "world/av/rollout/box",
        "world/agents/2",
        "world/paths",
        "world/av/anchors/0",
        "reward/total",
        "risk/n_safe",
        *(f"reward/{t}" for t in TERMS),
    ):
        assert entity in rows, entity
    assert all(r.static for r in rows["world/lanes"]) and all(r.static for r in rows["meta"])
    rec = read_recording(_file(folder, 0))
    assert rec.meta == meta_of(ep, 0) | {"version": rec.meta["version"]} and rec.meta["version"]
    # one TextLog line per edit, with the operation and the verdict
    assert len(rec.edits) == len(ep.records) == len(ep.steps) == 5
    assert rec.accepted == tuple(r.accepted for r in ep.records)
    rejected = [i for i, r in enumerate(ep.records) if not r.accepted]
    assert rejected and all(Reason(ep.records[i].reason).name in rec.edits[i] for i in rejected)
    for line, r in zip(rec.edits, ep.records, strict=True):
        assert Op(r.op).name in line and f"agent {r.agent}" in line
    # reward scalars equal the StepResult terms, per edit
    for term in TERMS:
        assert rec.rewards[term] == tuple(float(s.terms[term][0]) for s in ep.steps), term
    total = tuple(sum(float(s.terms[t][0]) for t in sorted(TERMS)) for s in ep.steps)
    assert rec.rewards["total"] == pytest.approx(total, abs=1e-12)
    assert rec.n_safe == tuple(int(r.n_safe[0]) for r in ep.risks)
    # the final anchors: green exactly where RiskResult.safe, drawn only where they exist
    final = ep.risks[-1]
    exists = final.exists[0].tolist()
    assert sorted(rec.anchors) == [m for m, e in enumerate(exists) if e]
    assert rec.anchor_safe == {m: bool(final.safe[0, m]) for m in rec.anchors}
    assert set(rec.anchor_safe.values()) == {True, False}  # both colours occur in this episode
    np.testing.assert_allclose(
        rec.anchors[0], final.anchors.state[0, 0, :, :2].double().numpy(), atol=1e-5
    )
    # boxes: the AV green (a safe anchor is left), perturbed / added agents in their colours
    sc = ep.scenarios[-1]
    assert rec.box_colors[0] == C.SAFE
    assert rec.box_colors[2] == C.KIND_COLORS["perturbed"]
    added = int(ep.steps[1].agent[0])
    assert ep.records[1].accepted and rec.box_colors[added] == C.KIND_COLORS["added"]
    assert rec.box_colors[1] == C.KIND_COLORS["original"]
    assert len(rec.regions) == int(sc.region_valid.sum()) == 1
    assert len(rec.lanes) == int((sc.lane_valid.sum(-1) >= 2).sum())
    # every box read back (the edit_step view: t_now) has the scenario's corners within 1e-4 m
    t = sc.t_now
    shown = [n for n in range(sc.num_agents) if bool(sc.agent_valid[0, n, t])]
    assert sorted(rec.boxes) == shown
    corners = box_corners(sc.agent_box[0, :, t].double()).numpy()  # [N, 4, 2]
    for n in shown:
        np.testing.assert_allclose(rec.boxes[n][:4], corners[n], atol=1e-4)
        np.testing.assert_allclose(rec.boxes[n][4], corners[n][0], atol=1e-4)  # closed
    # the drive
    assert rec.outcome.collided is False and rec.outcome.label == "safe"
    np.testing.assert_allclose(rec.driven, ep.drive.ego[0, :, :2].double().numpy(), atol=1e-5)


def test_the_hit_agent_stands_out(folder, episodes):
    ep = episodes[1]
    assert bool(ep.drive.collided[0])
    hit = int(ep.drive.collided_with[0])
    assert hit >= 1
    path = _file(folder, 1)
    assert path.name.endswith(("_collision.rrd", "_atfault.rrd"))
    rec = read_recording(path)
    assert rec.outcome.collided and rec.outcome.collided_with == hit
    assert rec.outcome.at_fault == bool(ep.drive.collided_at_fault[0])
    assert rec.box_colors[hit] == C.HIT
    assert [s for s, c in rec.box_colors.items() if c == C.HIT] == [hit]
    rows = read_rows(path)
    now = rows["world/now"][-1].data  # the edit_step view: the hit slot thick and magenta
    i = now["LineStrips2D:class_ids"].index(hit)
    assert now["LineStrips2D:radii"][i] == pytest.approx(C.HIT_RADIUS)
    assert sum(r > C.RADIUS * 2 for r in now["LineStrips2D:radii"]) == 1
    track = [r for r in rows[f"world/agents/{hit}"] if "sim_time" in r.times]  # and on sim_time
    assert track and C.unpack(int(track[-1].data["LineStrips2D:colors"][0])) == C.HIT
    assert "world/av/rollout/hit" in read_rows(path)


def test_only_edit_step_and_sim_time_timelines(folder):
    path = _file(folder, 0)
    rows = read_rows(path)
    seen = {t for rs in rows.values() for r in rs for t in r.times}
    assert seen == set(TIMELINES)
    for chunk in RrdReader(path).stream():
        assert set(chunk.timeline_names) <= set(TIMELINES), chunk.entity_path
    assert RrdReader(path).blueprints()  # the default layout travels with the file
    sim = sorted({r.times["sim_time"] for r in rows["world/av"] if "sim_time" in r.times})
    assert sim[:2] == [0.0, 0.1] and len(sim) == 61  # the whole logged window at dt = 0.1 s


def test_same_input_gives_the_same_data(tmp_path, episodes):
    a = write(episodes[0], tmp_path / "a", 0)
    b = write(episodes[0], tmp_path / "b", 0)
    assert a.name == b.name
    # rerun stamps rows with time-based RowIds, so the bytes differ; the data do not
    assert read_rows(a) == read_rows(b)
    ra, rb = (RrdReader(p).recordings()[0] for p in (a, b))
    assert ra.recording_id == rb.recording_id


def test_policy_modes():
    every, off = RecordingPolicy(RecordMode.EVERY), RecordingPolicy()
    k3 = RecordingPolicy(RecordMode.EVERY_K, k=3)
    col = RecordingPolicy(RecordMode.COLLISIONS)
    assert [every.should_record(i) for i in range(3)] == [True] * 3
    assert [off.should_record(i, True) for i in range(3)] == [False] * 3
    assert [k3.should_record(i) for i in range(7)] == [True, False, False, True, False, False, True]
    assert col.should_record(5) and col.should_record(5, True) and not col.should_record(5, False)
    with pytest.raises(ValueError, match="k"):
        RecordingPolicy(RecordMode.EVERY_K, k=0)


def test_collisions_policy_keeps_collided_and_deletes_only_its_own_files(tmp_path, episodes):
    d = tmp_path / "rec"
    d.mkdir()
    mine = {
        d / "notes.txt": b"keep me",
        d / "someone_else.rrd": b"not ours",
        d / "x.rrd.part.bak": b"1",
    }
    for p, data in mine.items():
        p.write_bytes(data)
    policy = RecordingPolicy(RecordMode.COLLISIONS)
    assert write(episodes[0], d, 0, keep=policy) is None
    kept = write(episodes[1], d, 1, keep=policy)
    assert kept is not None and kept.exists() and "_ep0001_" in kept.name
    assert sorted(p.name for p in d.iterdir()) == sorted([kept.name, *(p.name for p in mine)])
    assert all(p.read_bytes() == data for p, data in mine.items())
    assert read_recording(kept).outcome.collided


def test_an_exception_leaves_no_file_under_the_final_name(tmp_path, episodes):
    path = tmp_path / "ep.rrd"
    with pytest.raises(RuntimeError, match="boom"):
        with EpisodeRecorder(path, meta={"scenario_id": "x"}) as rec:
            rec.base(episodes[0].scenarios[0])
            assert rec.part.exists() and not path.exists()  # written under .part meanwhile
            raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []  # the .part file is removed, nothing is left
    with EpisodeRecorder(path, meta={"scenario_id": "x"}) as rec:
        rec.base(episodes[0].scenarios[0])
    assert read_recording(path).meta["scenario_id"] == "x" and read_recording(path).outcome is None
    with pytest.raises(InputError, match="exists"):
        EpisodeRecorder(path, meta={})


def test_bad_input_names_it(tmp_path, episodes):
    two = episodes[0].scenarios[0].index(torch.tensor([0, 0]))
    with EpisodeRecorder(tmp_path / "a.rrd", meta={}) as rec:
        with pytest.raises(InputError, match="B = 1"):
            rec.base(two)
        with pytest.raises(InputError, match="kind"):
            rec.edit(0, episodes[0].scenarios[1], episodes[0].records[0], kind={2: "teleported"})
    bad = tmp_path / "bad.rrd"
    bad.write_bytes(b"this is not an rrd file at all" * 10)
    with pytest.raises(InputError, match="bad.rrd"):
        read_recording(bad)
    with pytest.raises(InputError, match="missing.rrd"):
        read_recording(tmp_path / "missing.rrd")


def test_file_names_and_default_folder():
    assert recording_name("highway-env:highway:seed=0:0", 3, "collision") == (
        "highway-env-highway-seed-0-0_ep0003_collision.rrd"
    )
    assert recording_name("a/b c", 12, "safe") == "a-b-c_ep0012_safe.rrd"
    assert str(default_folder("play", "20260101-120000")) == "recordings/play/20260101-120000"
    with pytest.raises(ValueError, match="outcome"):
        recording_name("x", 0, "boom")
