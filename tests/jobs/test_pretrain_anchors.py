"""`pretrain anchors` writes the shipped asset only with --install."""

import json

import pytest
import torch

from marl_edit import risk
from marl_edit.cli import main
from marl_edit.jobs import pretrain_anchors
from marl_edit.risk import default_prototypes_path, load_prototypes
from marl_edit.sources import dataset as D


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("anchors") / "hw"
    ds, _ = D.build_highway(out, n=3, seed=3, window=D.WindowConfig(max_agents=8), workers=1)
    assert len(ds) >= 2
    return out


def test_default_output_is_the_cache_not_the_asset(tiny_dataset, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("MARL_EDIT_CACHE", str(tmp_path / "cache"))
    shipped = default_prototypes_path()
    before = shipped.read_bytes()
    argv = ["pretrain", "anchors", "--k", "2", "--dataset", str(tiny_dataset), "--json"]
    assert main(argv) == 0
    summary = json.loads(capsys.readouterr().out)
    out = tmp_path / "cache" / "anchors" / "anchors_k2_s0.pt"
    assert summary["out"] == str(out) and summary["installed"] is None
    assert load_prototypes(out).shape == (2, 50, 3)
    assert shipped.read_bytes() == before


def test_out_and_install(tiny_dataset, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("MARL_EDIT_CACHE", str(tmp_path / "cache"))
    fake_asset = tmp_path / "assets" / "anchors_ngsim_k9.pt"
    monkeypatch.setattr(risk, "default_prototypes_path", lambda: fake_asset)
    out = tmp_path / "mine.pt"
    argv = ["pretrain", "anchors", "--k", "2", "--seed", "1", "--dataset", str(tiny_dataset)]
    assert main([*argv, "--out", str(out)]) == 0
    assert out.is_file() and not fake_asset.exists()
    assert "installed" not in capsys.readouterr().out
    assert main([*argv, "--out", str(out), "--install"]) == 0
    assert f"installed as {fake_asset}" in capsys.readouterr().out
    assert fake_asset.read_bytes() == out.read_bytes()
    assert torch.equal(load_prototypes(fake_asset), load_prototypes(out))


def test_missing_dataset_is_named(tmp_path, capsys):
    argv = ["pretrain", "anchors", "--dataset", str(tmp_path / "nope")]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "dataset:" in err and "nope" in err


def test_config_defaults_match_the_shipped_file():
    cfg = pretrain_anchors.Config()
    assert cfg.k == 9 and cfg.seed == 0 and not cfg.install
