"""Dataset builder: window cutting, frames, the train/held-out guard, the cache manifest."""

import dataclasses
import json
import math
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from marl_edit.errors import MarlEditError
from marl_edit.sources import dataset as D
from marl_edit.sources.commonroad import default_data_dir
from marl_edit.sources.synthetic import AgentSpec, make_scenario

DATA = default_data_dir()
need_data = pytest.mark.skipif(DATA is None, reason="NGSIM data not found; set MARL_EDIT_DATA")
SMALL_TRAIN = "USA_US101-1_1_T-1.xml"
SMALL_HELDOUT = "USA_US101-24_1_T-1.xml"


def _recording(steps=40):
    agents = [
        AgentSpec(0.0, 0.0, yaw=0.5, speed=10.0),
        AgentSpec(20.0, 4.0, speed=8.0),
        AgentSpec(-30.0, 8.0, speed=12.0, accel=0.5),
    ]
    return make_scenario(agents, steps=steps, dtype=torch.float64)


def test_cut_windows_counts_frames_and_kinematics():
    rec = _recording(40)
    cfg = D.WindowConfig(history_steps=5, future_steps=10, stride=5, max_agents=8)
    win, idx = D.cut_windows(rec, cfg)
    # starts 0, 5, ..., 24 -> 5 starts; 3 fully observed vehicles each -> 15 samples
    assert win.batch_size == 15 and win.num_steps == 16 and win.t_now == 5
    assert torch.equal(idx["start"], torch.tensor([0, 5, 10, 15, 20] * 3))
    assert torch.equal(idx["ego"], torch.tensor([0] * 5 + [1] * 5 + [2] * 5))
    # every sample's ego sits at the origin heading +x at now
    assert win.agent_xy[:, 0, 5].abs().max() < 1e-9
    assert win.agent_yaw[:, 0, 5].abs().max() < 1e-12
    # distances between agents are preserved by the frame change
    for w in range(win.batch_size):
        s, e = int(idx["start"][w]), int(idx["ego"][w])
        others = [i for i in range(3) if i != e]
        for k, i in enumerate(others, start=1):
            d_rec = (rec.agent_xy[0, i, s + 5] - rec.agent_xy[0, e, s + 5]).norm()
            d_win = win.agent_xy[w, k, 5].norm()
            assert abs(d_rec - d_win) < 1e-9
    # origin = the ego's world pose at now
    w = 7  # agent 1, start 10
    assert torch.allclose(idx["origin"][w, :2], rec.agent_xy[0, 1, 15])
    # speed is frame-invariant, heading relative to the ego's
    assert torch.allclose(win.agent_speed[w, 0], rec.agent_speed[0, 1, 10:26])
    assert abs(win.agent_yaw[0, 1, 5].item() - (0.0 - 0.5)) < 1e-12


def test_cut_windows_lanes_are_clipped_and_topology_remapped():
    rec = _recording(40)
    cfg = D.WindowConfig(
        history_steps=5, future_steps=10, stride=100, max_lanes=2, lane_radius=50.0
    )
    win, _ = D.cut_windows(rec, cfg)
    assert win.num_lanes == 2
    # the straight road has 3 lanes; only the 2 nearest to each ego are kept, neighbours remapped
    for b in range(win.batch_size):
        left, right = win.lane_left[b].tolist(), win.lane_right[b].tolist()
        for i in range(2):
            assert left[i] in (-1, 0, 1) and right[i] in (-1, 0, 1)
            if left[i] >= 0:
                assert right[left[i]] == i
    win.validate()


def test_no_window_fits_returns_none():
    win, idx = D.cut_windows(_recording(10), D.WindowConfig(history_steps=5, future_steps=10))
    assert win is None and idx == {}


def test_av_centric_keeps_agent_zero():
    win, idx = D.cut_windows(
        _recording(40),
        D.WindowConfig(history_steps=5, future_steps=10, stride=5, centric=D.Centric.AV),
    )
    assert set(idx["ego"].tolist()) == {0}


def test_window_config_rejects_bad_values():
    with pytest.raises(ValueError, match="stride"):
        D.WindowConfig(stride=0)
    with pytest.raises(ValueError, match="lane_radius"):
        D.WindowConfig(lane_radius=-1.0)


def test_split_of():
    assert D.split_of("/x/commonroad-ngsim/heldout/a.xml") is D.Split.HELDOUT
    assert D.split_of("/x/commonroad-ngsim/train/a.xml") is D.Split.TRAIN


def _layout(tmp_path):
    (tmp_path / "train").mkdir()
    (tmp_path / "heldout").mkdir()
    shutil.copy(DATA / "train" / SMALL_TRAIN, tmp_path / "train" / SMALL_TRAIN)
    shutil.copy(DATA / "heldout" / SMALL_HELDOUT, tmp_path / "heldout" / SMALL_HELDOUT)
    return tmp_path


@need_data
@pytest.mark.data
def test_heldout_can_never_enter_a_training_set(tmp_path):
    root = _layout(tmp_path)
    # directly, mixed into a folder list, or by file
    for sources in (
        [root / "heldout"],
        [root / "train", root / "heldout"],
        [root / "heldout" / SMALL_HELDOUT],
    ):
        with pytest.raises(D.SplitError, match="heldout file and cannot enter a train dataset"):
            D.build(sources, tmp_path / "out", split=D.Split.TRAIN)
        assert not (tmp_path / "out").exists()
    # and the reverse: evaluation sets stay pure
    with pytest.raises(D.SplitError, match="train file and cannot enter a heldout dataset"):
        D.build([root / "train"], tmp_path / "out", split=D.Split.HELDOUT)
    ds, _ = D.build([root / "train"], tmp_path / "tr", split=D.Split.TRAIN)
    assert all("heldout" not in Path(s["path"]).parts for s in ds.manifest["sources"])
    with pytest.raises(D.SplitError, match="is a train dataset, not heldout"):
        D.load(tmp_path / "tr", split=D.Split.HELDOUT)
    # a manifest edited to smuggle a held-out file in is refused on load
    m = json.loads((tmp_path / "tr" / "manifest.json").read_text())
    m["sources"].append({"path": str(root / "heldout" / SMALL_HELDOUT), "size": 1, "sha256": "x"})
    (tmp_path / "tr" / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(D.SplitError, match="lists held-out sources"):
        D.load(tmp_path / "tr")


@need_data
@pytest.mark.data
def test_build_is_cached_until_a_source_changes(tmp_path):
    root = _layout(tmp_path)
    out = tmp_path / "ds"
    ds, hit = D.build([root / "train"], out, split=D.Split.TRAIN)
    assert not hit and len(ds) > 0 and (out / "edges.json").is_file()
    ds2, hit2 = D.build([root / "train"], out, split=D.Split.TRAIN)
    assert hit2 and torch.equal(ds.windows.agent_xy, ds2.windows.agent_xy)
    # other parameters -> rebuild
    _, hit3 = D.build([root / "train"], out, split=D.Split.TRAIN, window=D.WindowConfig(stride=20))
    assert not hit3
    # a changed source file -> rebuild
    f = root / "train" / SMALL_TRAIN
    f.write_text(f.read_text().replace("</commonRoad>", "<!-- edited --></commonRoad>"))
    _, hit4 = D.build([root / "train"], out, split=D.Split.TRAIN, window=D.WindowConfig(stride=20))
    assert not hit4
    assert not list(tmp_path.glob("*.tmp"))


@need_data
@pytest.mark.data
def test_real_windows_are_sane(tmp_path):
    root = _layout(tmp_path)
    ds, _ = D.build([root / "train"], tmp_path / "ds", split=D.Split.TRAIN)
    w = ds.windows
    w.validate()
    assert w.num_steps == 61 and w.t_now == 10
    assert w.agent_valid[:, 0].all()  # agent-centric: the ego is observed over the window
    assert w.agent_xy[:, 0, 10].abs().max() < 1e-3
    # real freeway speeds
    v = w.agent_speed[:, 0]
    assert 0.0 <= v.min() and v.max() < 40.0
    # the index maps each window back to its recording
    assert int(ds.source.max()) == 0 and (ds.start >= 0).all()
    # the ego's heading at now matches the origin's
    assert (ds.origin[:, 2].abs() <= 2 * math.pi).all()


def test_highway_fallback_dataset(tmp_path):
    ds, hit = D.build_highway(
        tmp_path / "hw", n=2, seed=3, window=D.WindowConfig(max_agents=12), workers=1
    )
    assert not hit and len(ds) >= 2 and ds.split is D.Split.TRAIN
    assert ds.windows.agent_valid[:, 0].all()
    assert ds.edges().names == ("speed", "accel", "jerk")
    _, hit2 = D.build_highway(
        tmp_path / "hw", n=2, seed=3, window=D.WindowConfig(max_agents=12), workers=1
    )
    assert hit2


def test_load_errors_name_the_file(tmp_path):
    with pytest.raises(D.ScenarioError, match="not a dataset folder"):
        D.load(tmp_path)
    (tmp_path / "manifest.json").write_text("{not json")
    with pytest.raises(D.ScenarioError, match="manifest.json: not valid JSON"):
        D.load(tmp_path)
    (tmp_path / "manifest.json").write_text(json.dumps({"format": "other"}))
    with pytest.raises(D.ScenarioError, match="field 'format' is 'other'"):
        D.load(tmp_path)
    assert os.listdir(tmp_path) == ["manifest.json"]


# ----------------------------------------------------------------------------- output folder
# A build deletes nothing it did not create: these tests use tiny synthetic CommonRoad files, so
# they run without the NGSIM data.
SMALL = D.WindowConfig(history_steps=5, future_steps=14, stride=10, max_agents=4)


def _commonroad_text(n_steps: int = 40, seed: int = 0) -> str:
    """A 2018a file: one lanelet along +x, three cars on it for ``n_steps`` steps at 10 Hz with
    seed-dependent, slowly varying accelerations (so speed/accel/jerk histograms have spread)."""
    rng = torch.Generator().manual_seed(seed)
    body = (
        '<lanelet id="1"><leftBound><point><x>-50</x><y>2</y></point><point><x>600</x><y>2</y>'
        "</point></leftBound><rightBound><point><x>-50</x><y>-2</y></point><point><x>600</x>"
        "<y>-2</y></point></rightBound></lanelet>"
    )
    for k in range(3):
        a = 0.5 * torch.randn(n_steps, generator=rng).cumsum(0) / n_steps
        v = (10.0 + 2 * k + torch.cumsum(a, 0) * 0.1).clamp(min=1.0)
        x = 20.0 * k + torch.cumsum(v, 0) * 0.1
        states = "".join(
            f"<state><position><point><x>{float(x[i]):.4f}</x><y>0</y></point></position>"
            f"<orientation><exact>0</exact></orientation><time><exact>{i / 10:.1f}</exact></time>"
            f"<velocity><exact>{float(v[i]):.4f}</exact></velocity></state>"
            for i in range(n_steps)
        )
        body += (
            f'<obstacle id="{10 + k}"><role>dynamic</role><type>car</type><shape><rectangle>'
            f"<length>4.5</length><width>1.8</width></rectangle></shape>"
            f"<trajectory>{states}</trajectory></obstacle>"
        )
    return (
        '<?xml version="1.0" encoding="utf-8"?>\n<commonRoad commonRoadVersion="2018a" '
        f'benchmarkID="T" timeStepSize="0.1">{body}</commonRoad>\n'
    )


def _inputs(tmp_path: Path, n: int = 2) -> Path:
    """``tmp_path/train`` with ``n`` synthetic recordings."""
    src = tmp_path / "train"
    src.mkdir()
    for i in range(n):
        (src / f"rec{i}.xml").write_text(_commonroad_text(seed=i))
    return src


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


def test_out_that_is_or_holds_an_input_is_refused_and_inputs_survive(tmp_path):
    src = _inputs(tmp_path)
    before = _snapshot(tmp_path)
    (tmp_path / "sub").mkdir()
    for out, why in (
        (src, "is the input"),
        (src / ".", "is the input"),
        (src / "rec0.xml", "is the input"),
        (tmp_path, "contains the input"),
        (src / ".." / "sub" / "..", "contains the input"),
        (Path("/"), "contains the input"),
    ):
        with pytest.raises(D.OutputFolderError, match=why) as info:
            D.build([src], out, split=D.Split.TRAIN, window=SMALL)
        assert str(out) in str(info.value)
        assert isinstance(info.value, MarlEditError)
    # the same when the input is named by file
    with pytest.raises(D.OutputFolderError, match="is the input"):
        D.build([src / "rec1.xml"], src / "rec1.xml", split=D.Split.TRAIN, window=SMALL)
    (tmp_path / "sub").rmdir()
    assert _snapshot(tmp_path) == before and sorted(os.listdir(tmp_path)) == ["train"]


def test_out_that_is_not_our_dataset_is_refused_and_survives(tmp_path):
    src = _inputs(tmp_path, 1)
    notes = tmp_path / "notes"
    notes.mkdir()
    (notes / "todo.txt").write_text("keep me")
    a_file = tmp_path / "file.bin"
    a_file.write_bytes(b"\x00data")
    other = tmp_path / "other"
    other.mkdir()
    (other / "manifest.json").write_text(json.dumps({"format": "someone-else", "version": 1}))
    cases = [
        (notes, "not a dataset \\(no manifest.json; it holds todo.txt\\)"),
        (a_file, "is a file, not a folder"),
        (other, "manifest.json is not a marl-edit-dataset manifest"),
    ]
    before = _snapshot(tmp_path)
    for out, why in cases:
        with pytest.raises(D.OutputFolderError, match=why) as info:
            D.build([src], out, split=D.Split.TRAIN, window=SMALL)
        assert str(out) in str(info.value)
    # build_highway applies the same rules (and refuses before simulating anything)
    with pytest.raises(D.OutputFolderError, match="not a dataset"):
        D.build_highway(notes, n=1)
    # one of our datasets holding a file a build did not write is refused too
    ds_dir = tmp_path / "ds"
    D.build([src], ds_dir, split=D.Split.TRAIN, window=SMALL)
    (ds_dir / "my_notes.md").write_text("mine")
    with pytest.raises(D.OutputFolderError, match="entries a build did not write: my_notes.md"):
        D.build([src], ds_dir, split=D.Split.TRAIN, window=SMALL, force=True)
    assert (ds_dir / "my_notes.md").read_text() == "mine"
    after = _snapshot(tmp_path)
    assert {k: v for k, v in after.items() if not k.startswith("ds/")} == before


def test_empty_folder_and_missing_parents_are_used(tmp_path):
    src = _inputs(tmp_path, 1)
    empty = tmp_path / "empty"
    empty.mkdir()
    ds, hit = D.build([src], empty, split=D.Split.TRAIN, window=SMALL)
    assert not hit and len(ds) > 0 and sorted(os.listdir(empty)) == sorted(D.DATASET_FILES)
    deep = tmp_path / "a" / "b" / "ds"
    ds, _ = D.build([src], deep, split=D.Split.TRAIN, window=SMALL)
    assert (deep / "manifest.json").is_file()
    assert os.listdir(tmp_path / "a" / "b") == ["ds"]  # no temporary folder left beside it


def test_rebuild_replaces_a_previous_dataset_and_never_uses_a_fixed_sibling(tmp_path):
    src = _inputs(tmp_path)
    out = tmp_path / "ds"
    # the old builder wiped and reused "<out>.tmp": a user's folder of that name must survive
    (tmp_path / "ds.tmp").mkdir()
    (tmp_path / "ds.tmp" / "precious.txt").write_text("x")
    first, hit = D.build([src], out, split=D.Split.TRAIN, window=SMALL)
    assert not hit
    wider = dataclasses.replace(SMALL, stride=5)
    second, hit = D.build([src], out, split=D.Split.TRAIN, window=wider)
    assert not hit and len(second) > len(first)
    assert D.load(out).manifest["window"]["stride"] == 5
    third, hit = D.build([src], out, split=D.Split.TRAIN, window=wider, force=True)
    assert not hit and torch.equal(third.windows.agent_xy, second.windows.agent_xy)
    assert sorted(os.listdir(tmp_path)) == ["ds", "ds.tmp", "train"]
    assert (tmp_path / "ds.tmp" / "precious.txt").read_text() == "x"
    # a damaged dataset of ours (a file deleted) is rebuilt, not a crash
    (out / "index.safetensors").unlink()
    _, hit = D.build([src], out, split=D.Split.TRAIN, window=wider)
    assert not hit and (out / "index.safetensors").is_file()


def test_interrupted_build_keeps_the_previous_dataset_and_leaves_no_temp_folder(
    tmp_path, monkeypatch
):
    src = _inputs(tmp_path)
    out = tmp_path / "ds"
    D.build([src], out, split=D.Split.TRAIN, window=SMALL)
    before = _snapshot(out)

    def stop(done, total, name):
        raise KeyboardInterrupt  # Ctrl-C after the first file

    wider = dataclasses.replace(SMALL, stride=5)
    with pytest.raises(KeyboardInterrupt):
        D.build([src], out, split=D.Split.TRAIN, window=wider, progress=stop)
    assert _snapshot(out) == before and sorted(os.listdir(tmp_path)) == ["ds", "train"]

    # interrupted while writing the new folder: its temporary folder is removed
    def broken_save(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(D.scenario_io, "save", broken_save)
    with pytest.raises(OSError, match="disk full"):
        D.build([src], out, split=D.Split.TRAIN, window=wider)
    assert _snapshot(out) == before and sorted(os.listdir(tmp_path)) == ["ds", "train"]
    assert D.load(out).manifest["window"]["stride"] == SMALL.stride


def test_bad_sources_give_clear_errors_and_write_nothing(tmp_path):
    src = _inputs(tmp_path, 1)
    out = tmp_path / "ds"
    with pytest.raises(D.DatasetError, match="nowhere: no such file or folder"):
        D.build([tmp_path / "nowhere"], out, split=D.Split.TRAIN)
    (tmp_path / "none").mkdir()
    with pytest.raises(D.DatasetError, match="none: no recordings found for loader 'commonroad'"):
        D.build([tmp_path / "none"], out, split=D.Split.TRAIN)
    with pytest.raises(D.DatasetError, match="unknown loader 'csv'"):
        D.build([src], out, split=D.Split.TRAIN, loader="csv")
    with pytest.raises(D.DatasetError, match="rec0.xml: is a file; the argoverse2 loader"):
        D.build([src / "rec0.xml"], out, split=D.Split.TRAIN, loader="argoverse2")
    # a folder whose name ends in .xml is not a recording; an empty file names itself
    (src / "folder.xml").mkdir()
    (src / "empty.xml").write_text("")
    from marl_edit.sources.commonroad import CommonRoadError

    with pytest.raises(CommonRoadError, match="empty.xml: the file is empty"):
        D.build([src], out, split=D.Split.TRAIN, window=SMALL)
    (src / "empty.xml").write_text(_commonroad_text().replace("<x>", "<x>nan", 1))
    with pytest.raises(CommonRoadError, match="empty.xml: lanelet 1: field 'leftBound/point"):
        D.build([src], out, split=D.Split.TRAIN, window=SMALL)
    assert sorted(os.listdir(tmp_path)) == ["none", "train"]


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"n": 0}, "build_highway: n must be >= 1, got 0"),
        ({"seed": -1}, "build_highway: seed must be >= 0, got -1"),
        ({"seed": 1.5}, "build_highway: seed must be an int, got 1.5"),
        ({"workers": 0}, "build_highway: workers must be >= 1, got 0"),
        ({"world": "moon"}, "unknown world 'moon'"),
    ],
)
def test_build_highway_arguments(tmp_path, kwargs, message):
    with pytest.raises(D.DatasetError, match=message):
        D.build_highway(tmp_path / "hw", **kwargs)
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("history_steps", -1, "WindowConfig.history_steps must be >= 0, got -1"),
        ("future_steps", 0, "WindowConfig.future_steps must be >= 1, got 0"),
        ("stride", 2.0, "WindowConfig.stride must be an int, got 2.0"),
        ("max_agents", 0, "WindowConfig.max_agents must be >= 1, got 0"),
        ("max_lanes", True, "WindowConfig.max_lanes must be an int, got True"),
        ("lane_radius", float("nan"), "WindowConfig.lane_radius must be a finite number, got nan"),
        ("lane_radius", float("inf"), "WindowConfig.lane_radius must be a finite number, got inf"),
        ("lane_radius", 0.0, "WindowConfig.lane_radius must be > 0, got 0.0"),
        ("min_speed", -0.5, "WindowConfig.min_speed must be >= 0, got -0.5"),
        ("min_speed", float("nan"), "WindowConfig.min_speed must be a finite number, got nan"),
        ("centric", "agent", "WindowConfig.centric must be a Centric, got 'agent'"),
    ],
)
def test_window_config_checks_each_field(field, value, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        D.WindowConfig(**{field: value})


# ----------------------------------------------------------------------------- held-out content
def test_shipped_heldout_hash_list_is_well_formed():
    data = json.loads(D.HELDOUT_HASHES.read_text())
    assert data["format"] == D.HELDOUT_HASHES_FORMAT and data["version"] == 1
    assert len(data["files"]) == 12  # the NGSIM heldout/ folder (see its README)
    assert all(re.fullmatch(r"[0-9a-f]{64}", h) for h in data["files"].values())
    assert set(D.heldout_hashes().values()) == set(data["files"])


def test_a_train_build_refuses_content_from_the_heldout_list(tmp_path, monkeypatch):
    """Without the real data: pretend one synthetic file is held out by its hash."""
    src = _inputs(tmp_path)
    sha = D.sha256_file(src / "rec1.xml")
    monkeypatch.setattr(D, "heldout_hashes", lambda: {sha: "USA_Fake-1.xml"})
    with pytest.raises(D.SplitError) as info:
        D.build([src], tmp_path / "ds", split=D.Split.TRAIN, window=SMALL)
    msg = str(info.value)
    assert "rec1.xml: has the content of the held-out file USA_Fake-1.xml" in msg
    assert not (tmp_path / "ds").exists()
    # a held-out build of it is fine by content (path decides the split there)
    held = tmp_path / "heldout"
    shutil.copytree(src, held)
    ds, _ = D.build([held], tmp_path / "hd", split=D.Split.HELDOUT, window=SMALL)
    assert ds.split is D.Split.HELDOUT


@need_data
@pytest.mark.data
def test_a_copied_and_renamed_heldout_file_is_refused(tmp_path):
    (tmp_path / "train").mkdir()
    shutil.copy(DATA / "heldout" / SMALL_HELDOUT, tmp_path / "train" / "x.xml")
    with pytest.raises(D.SplitError) as info:
        D.build([tmp_path / "train"], tmp_path / "out", split=D.Split.TRAIN)
    msg = str(info.value)
    assert str(tmp_path / "train" / "x.xml") in msg and SMALL_HELDOUT in msg
    assert "cannot enter a train dataset" in msg
    assert sorted(os.listdir(tmp_path)) == ["train"]
    # a train manifest edited to list that content under an innocent path is refused on load
    shutil.copy(DATA / "train" / SMALL_TRAIN, tmp_path / "train" / "x.xml")
    D.build([tmp_path / "train"], tmp_path / "tr", split=D.Split.TRAIN)
    m = json.loads((tmp_path / "tr" / "manifest.json").read_text())
    m["sources"][0]["sha256"] = D.sha256_file(DATA / "heldout" / SMALL_HELDOUT)
    (tmp_path / "tr" / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(D.SplitError, match="lists held-out sources"):
        D.load(tmp_path / "tr")


@need_data
@pytest.mark.data
def test_shipped_heldout_hashes_match_the_heldout_folder():
    files = sorted(p for p in (DATA / "heldout").rglob("*") if p.is_file())
    actual = {p.relative_to(DATA / "heldout").as_posix(): D.sha256_file(p) for p in files}
    assert json.loads(D.HELDOUT_HASHES.read_text())["files"] == actual
    # and the documented command agrees, byte for byte
    tool = Path(__file__).resolve().parents[2] / "tools" / "heldout_hashes.py"
    run = subprocess.run(
        [sys.executable, str(tool), "--check", "--data", str(DATA)],
        capture_output=True,
        text=True,
        check=False,
    )
    assert run.returncode == 0, run.stderr
    assert "up to date (12 files)" in run.stdout


def test_load_refuses_broken_folders(tmp_path):
    with pytest.raises(D.DatasetError, match="nowhere: not a dataset folder"):
        D.load(tmp_path / "nowhere")
    src = _inputs(tmp_path, 1)
    out = tmp_path / "ds"
    D.build([src], out, split=D.Split.TRAIN, window=SMALL)
    m = json.loads((out / "manifest.json").read_text())
    (out / "manifest.json").write_text(json.dumps({**m, "sources": "all"}))
    with pytest.raises(D.DatasetError, match="field 'sources' must be a list"):
        D.load(out)
    (out / "manifest.json").write_text(json.dumps({**m, "version": 99}))
    with pytest.raises(D.DatasetError, match="field 'version' is 99"):
        D.load(out)
    (out / "manifest.json").write_text(json.dumps(m))
    (out / "index.safetensors").write_bytes(b"garbage")
    with pytest.raises(D.DatasetError, match="index.safetensors: not a readable safetensors"):
        D.load(out)


def _chain_recording(n_lanelets=60, seg=4.0, speed=15.0, steps=61):
    """One straight road cut into ``n_lanelets`` short lanelets of ``seg`` m, each the single
    successor of the one before (like NGSIM's 10-25 m lanelets, only shorter), the ego in the
    middle at ``speed``."""
    from marl_edit.scenario import Scenario

    xs = torch.arange(n_lanelets, dtype=torch.float64) * seg - n_lanelets * seg / 2
    lane_xy = torch.stack([torch.stack([xs, xs + seg], -1), torch.zeros(n_lanelets, 2)], -1)
    succ = torch.arange(1, n_lanelets + 1)
    succ[-1] = -1
    road = {
        "lane_xy": lane_xy[None],
        "lane_valid": torch.ones(1, n_lanelets, 2, dtype=torch.bool),
        "lane_width": torch.full((1, n_lanelets), 3.6, dtype=torch.float64),
        "lane_speed_limit": torch.zeros(1, n_lanelets, dtype=torch.float64),
        "lane_left": torch.full((1, n_lanelets), -1),
        "lane_right": torch.full((1, n_lanelets), -1),
        "lane_succ": succ[None, :, None],
    }
    sc = make_scenario([AgentSpec(-10.0, 0.0, speed=speed)], road, steps=steps, t_now=10)
    assert isinstance(sc, Scenario)
    return sc.replace(scenario_id=("chain",))


def _reachable_length(win, b: int, lane: int) -> float:
    """Arc length along successors (first successor) from ``lane`` in window ``b``."""
    total, seen = 0.0, set()
    while lane >= 0 and lane not in seen:
        seen.add(lane)
        total += float(win.lane_length[b, lane])
        lane = int(win.lane_succ[b, lane, 0])
    return total


def test_window_keeps_every_lane_within_reach_and_its_successor_links():
    """A successor chain longer than the old 32-nearest-lanelets cut: the window keeps it
    connected over the whole horizon (v * 5 s = 75 m ahead), and the far ends are open."""
    rec = _chain_recording()
    cfg = D.WindowConfig(history_steps=10, future_steps=50, centric=D.Centric.AV)
    win, idx = D.cut_windows(rec, cfg)
    assert win.num_lanes > 32 and int(idx["lanes_dropped"].max()) == 0
    ego_lane = int(
        (
            (win.lane_xy[0, :, 0, 0] <= 0) & (win.lane_xy[0, :, 1, 0] > 0) & win.lane_valid[0, :, 0]
        ).nonzero()[0]
    )
    ahead = _reachable_length(win, 0, ego_lane)
    assert ahead >= 15.0 * 5.0, ahead
    # with a cap of 32 lanes (the old budget, which by distance to the AV now stopped at about
    # 16 lanelets x 4 m = 64 m ahead) the cut keeps the lanes along the AV's logged path, so
    # the road ahead stays connected and the lanes behind it are what is dropped
    capped = D.WindowConfig(history_steps=10, future_steps=50, centric=D.Centric.AV, max_lanes=32)
    win32, idx32 = D.cut_windows(rec, capped)
    lane32 = int(
        (
            (win32.lane_xy[0, :, 0, 0] <= 0)
            & (win32.lane_xy[0, :, 1, 0] > 0)
            & win32.lane_valid[0, :, 0]
        ).nonzero()[0]
    )
    assert _reachable_length(win32, 0, lane32) >= 15.0 * 5.0
    assert int(idx32["lanes_dropped"][0]) > 0
    assert float(win32.lane_xy[0, :, 0, 0][win32.lane_valid[0, :, 0]].min()) > -40.0
    # the window's map ends where the chain was cut: open there, and successor-less
    last = (win.lane_succ[0, :, 0] < 0) & win.lane_valid[0, :, 0]
    assert win.lane_open[0, last, 1].all()
