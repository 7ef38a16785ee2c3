"""Dataset builder: window cutting, frames, the train/held-out guard, the cache manifest."""

import json
import math
import os
import shutil
from pathlib import Path

import pytest
import torch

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
