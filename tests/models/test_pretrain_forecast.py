"""`pretrain forecast` end to end on the CI budget: summary, exact resume, the encoder file."""

import json
from pathlib import Path

import pytest
import torch

from marl_edit.cli import main
from marl_edit.models import VectorNet, load_encoder

CI = str(Path(__file__).resolve().parents[2] / "configs" / "forecast_ci.yaml")


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    """One highway-env traffic cache for every run of this module."""
    return tmp_path_factory.mktemp("forecast-cache")


def run(out: Path, capsys, *extra) -> dict:
    argv = ["pretrain", "forecast", "--config", CI, f"output={out}", "progress=false", "--json"]
    assert main([*argv, *extra]) == 0
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def weights(path) -> dict:
    return torch.load(path, weights_only=True)["state_dict"]


def test_job_end_to_end_and_exact_resume(tmp_path, cache, monkeypatch, capsys):
    monkeypatch.setenv("MARL_EDIT_CACHE", str(cache))
    full = run(tmp_path / "full", capsys)
    for key in ("encoder", "train_loss", "heldout", "train_windows", "heldout_windows", "seconds"):
        assert key in full, key
    h = full["heldout"]
    assert {"minADE_6", "minFDE_6", "cv_ADE", "cv_FDE", "targets"} <= set(h)
    assert h["targets"] > 0 and full["epochs"] == 2 and len(full["history"]) == 2
    assert "highway" in full["train_data"] and "1000003" in full["heldout_data"]

    # 1 epoch, then resumed to 2 in the same folder: the same weights as 2 uninterrupted epochs
    run(tmp_path / "resumed", capsys, "epochs=1")
    resumed = run(tmp_path / "resumed", capsys)
    assert resumed["history"] == [
        {**r, "seconds": s["seconds"]}
        for r, s in zip(full["history"], resumed["history"], strict=True)
    ]
    a, b = weights(full["encoder"]), weights(resumed["encoder"])
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)

    enc = load_encoder(full["encoder"])
    assert isinstance(enc, VectorNet) and enc.cfg.hidden == 16


def test_other_config_refuses_the_checkpoint(tmp_path, cache, monkeypatch, capsys):
    monkeypatch.setenv("MARL_EDIT_CACHE", str(cache))
    run(tmp_path, capsys, "epochs=1")
    argv = ["pretrain", "forecast", "--config", CI, f"output={tmp_path}", "lr=0.5"]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert "lr" in err and "checkpoint" in err
