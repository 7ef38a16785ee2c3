"""Clustered anchors fitted on real train futures: the shipped file, its reproduction, its use."""

import pytest
import torch

from marl_edit.risk import (
    AnchorRisk,
    default_prototypes_path,
    fit_prototypes,
    load_prototypes,
    place_prototypes,
    save_prototypes,
)
from marl_edit.sources.commonroad import default_data_dir
from marl_edit.sources.synthetic import AgentSpec, make_scenario


def test_shipped_prototypes_load_and_are_ordered():
    protos = load_prototypes(default_prototypes_path())
    assert protos.shape == (9, 50, 3)
    final_x = protos[:, -1, 0]
    assert (final_x[1:] >= final_x[:-1]).all()  # slowest first
    assert final_x[0] < 15.0 and final_x[-1] > 80.0  # from near-stop to ~19 m/s over 5 s


@pytest.mark.data
@pytest.mark.skipif(default_data_dir() is None, reason="NGSIM data not found; set MARL_EDIT_DATA")
def test_shipped_prototypes_are_reproduced_from_train(tmp_path):
    from marl_edit.jobs.train_windows import ngsim_train

    ds = ngsim_train()  # the cached build the other tests on train/ share (built once a run)
    save_prototypes(tmp_path / "p.pt", fit_prototypes(ds.windows, 9, seed=0), fitted_on="t", seed=0)
    assert torch.equal(
        load_prototypes(tmp_path / "p.pt"), load_prototypes(default_prototypes_path())
    )


def test_placed_prototypes_drive_the_risk_model():
    protos = load_prototypes(default_prototypes_path())
    empty = make_scenario([AgentSpec(0.0, 4.0, speed=15.0)])
    blocked = make_scenario([AgentSpec(0.0, 4.0, speed=15.0), AgentSpec(30.0, 4.0)])
    risk = AnchorRisk()
    straight = protos[:, -1, 1].abs() < 2.0  # the lane-keeping prototypes
    r_empty = risk(empty, place_prototypes(protos, empty))
    assert r_empty.safe[0, straight].all()
    r_blocked = risk(blocked, place_prototypes(protos, blocked))
    reaches = protos[:, :, 0].max(-1).values > 30.0 - 5.0  # prototypes that get to the car
    assert not r_blocked.safe[0, straight & reaches].any()
    assert r_blocked.safe[0, straight & ~reaches].all()


def test_config_selects_clustered_anchors():
    from marl_edit.risk import AnchorKind, RiskConfig

    sc = make_scenario([AgentSpec(0.0, 4.0, speed=15.0), AgentSpec(30.0, 4.0)])
    r = AnchorRisk(RiskConfig(anchor_kind=AnchorKind.CLUSTERED))(sc)
    assert r.safe.shape == (1, 9) and r.anchors.names[0] == "cluster:0"
    ref = AnchorRisk()(sc, place_prototypes(load_prototypes(default_prototypes_path()), sc))
    assert torch.equal(r.safe, ref.safe)


def test_bad_prototype_files(tmp_path):
    with pytest.raises(ValueError, match="no such anchor prototype file"):
        load_prototypes(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"junk")
    with pytest.raises(ValueError, match="not a readable anchor prototype file"):
        load_prototypes(tmp_path / "junk.pt")
    torch.save({"format": "other"}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="field 'format' is 'other'"):
        load_prototypes(tmp_path / "other.pt")
    torch.save(
        {"format": "marl-edit-anchor-prototypes", "centers": torch.zeros(3)}, tmp_path / "shape.pt"
    )
    with pytest.raises(ValueError, match="field 'centers' must be"):
        load_prototypes(tmp_path / "shape.pt")
