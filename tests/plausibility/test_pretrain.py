"""Pretraining: resume from checkpoints, determinism, clear errors on bad files and configs."""

import json

import pytest
import torch

from marl_edit import checkpoint
from marl_edit.checkpoint import CheckpointError
from marl_edit.cli import main
from marl_edit.config import ConfigError, build, load_config
from marl_edit.jobs.pretrain_plausibility import Config, pretrain, resolve_config
from marl_edit.plausibility import PlausibilityError, load_model
from marl_edit.plausibility.base import ModelKind
from marl_edit.scenario import save
from marl_edit.testing.plausibility import traffic

SMALL = {
    "features": {"max_agents": 4, "max_lanes": 4, "lane_points": 6},
}


@pytest.fixture(scope="module")
def data_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("data") / "traffic.scn.safetensors"
    save(traffic(12, seed=5, dtype=torch.float32), path)
    return path


def config(data_file, out, kind="both", **kw) -> Config:
    d = {
        "kind": kind,
        "data": "file",
        "data_file": str(data_file),
        "epochs": 1,
        "batch_size": 16,
        "val_fraction": 0.25,
        "output": str(out),
        "progress": False,
        "cvae": {**SMALL, "dim": 16, "heads": 2, "hidden": 32, "z_dim": 4},
        "ar": {**SMALL, "dim": 16, "heads": 2, "hidden": 16},
    }
    d.update(kw)
    return _build(d)


def _build(d):
    return build(Config, d)


def weights(path):
    return load_model(path).state_dict()


def assert_same(a, b):
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k


def test_resume_equals_uninterrupted_run(data_file, tmp_path):
    logs = []
    one = pretrain(config(data_file, tmp_path / "resumed", epochs=1), progress=logs.append)
    first = {k: weights(p) for k, p in one.items()}
    logs.clear()
    two = pretrain(config(data_file, tmp_path / "resumed", epochs=2), progress=logs.append)
    assert any("resuming" in s and "epoch 1" in s for s in logs), logs
    assert not any("epoch 1/2" in s for s in logs), "restarted instead of resuming"
    assert any("epoch 2/2" in s for s in logs)
    fresh = pretrain(config(data_file, tmp_path / "fresh", epochs=2), progress=lambda s: None)
    for k in (ModelKind.CVAE, ModelKind.AR):
        resumed, straight = weights(two[k]), weights(fresh[k])
        assert_same(resumed, straight)
        assert any(not torch.equal(first[k][n], resumed[n]) for n in resumed)
    ck = torch.load(tmp_path / "resumed" / "checkpoint-cvae.pt", weights_only=True)
    assert ck["format"] == checkpoint.FORMAT and ck["version"] == checkpoint.VERSION
    assert ck["epoch"] == 2 and len(ck["extra"]["history"]) == 2
    assert "optimizer" in ck and "rng" in ck and ck["name"] == "cvae"


def test_same_seed_same_weights_other_seed_differs(data_file, tmp_path):
    a = pretrain(config(data_file, tmp_path / "a", kind="cvae"), progress=lambda s: None)
    b = pretrain(config(data_file, tmp_path / "b", kind="cvae"), progress=lambda s: None)
    c = pretrain(config(data_file, tmp_path / "c", kind="cvae", seed=1), progress=lambda s: None)
    wa, wb, wc = (weights(x[ModelKind.CVAE]) for x in (a, b, c))
    assert_same(wa, wb)
    assert any(not torch.equal(wa[k], wc[k]) for k in wa)
    assert (a[ModelKind.CVAE]).read_bytes() != b"" and a[ModelKind.CVAE].stat().st_size < 5e6


def test_final_file_loads_weights_only_with_normaliser(data_file, tmp_path):
    p = pretrain(config(data_file, tmp_path / "m", kind="ar"), progress=lambda s: None)[
        ModelKind.AR
    ]
    raw = torch.load(p, weights_only=True)
    assert raw["kind"] == "ar" and raw["normalizer"]["format"] == "marl_edit.piecewise_normalizer"
    model = load_model(p)
    sc = traffic(3, seed=9, dtype=torch.float32)
    with torch.no_grad():
        r = model.reward(sc, 0)
    assert r.shape == (3,) and ((r >= 0) & (r <= 1)).all()


def test_malformed_checkpoint_names_file_and_field(data_file, tmp_path):
    out = tmp_path / "bad"
    pretrain(config(data_file, out, kind="cvae"), progress=lambda s: None)
    ck_path = out / "checkpoint-cvae.pt"
    ck = torch.load(ck_path, weights_only=True)
    del ck["optimizer"]
    torch.save(ck, ck_path)
    with pytest.raises(CheckpointError, match=r"checkpoint-cvae\.pt.*'optimizer'"):
        pretrain(config(data_file, out, kind="cvae", epochs=2), progress=lambda s: None)
    ck["optimizer"] = {}
    ck["version"] = 99
    torch.save(ck, ck_path)
    with pytest.raises(CheckpointError, match=r"checkpoint-cvae\.pt.*'version' is 99"):
        pretrain(config(data_file, out, kind="cvae", epochs=2), progress=lambda s: None)
    ck_path.write_bytes(b"not a torch file")
    with pytest.raises(CheckpointError, match=r"checkpoint-cvae\.pt.*not a readable"):
        pretrain(config(data_file, out, kind="cvae", epochs=2), progress=lambda s: None)


def test_checkpoint_from_another_config_is_refused(data_file, tmp_path):
    out = tmp_path / "cfg"
    pretrain(config(data_file, out, kind="cvae"), progress=lambda s: None)
    with pytest.raises(CheckpointError, match=r"checkpoint-cvae\.pt.*field 'lr'"):
        pretrain(config(data_file, out, kind="cvae", epochs=2, lr=0.01), progress=lambda s: None)
    with pytest.raises(CheckpointError, match=r"checkpoint-cvae\.pt.*field 'model\.dim'"):
        cvae = {**SMALL, "dim": 32, "heads": 2, "hidden": 32, "z_dim": 4}
        pretrain(config(data_file, out, kind="cvae", epochs=2, cvae=cvae), progress=lambda s: None)


def test_malformed_model_file_names_field(data_file, tmp_path):
    p = pretrain(config(data_file, tmp_path / "mf", kind="cvae"), progress=lambda s: None)
    raw = torch.load(p[ModelKind.CVAE], weights_only=True)
    raw["state_dict"]["prior.0.weight"] = torch.zeros(3, 3)
    bad = tmp_path / "bad_model.pt"
    torch.save(raw, bad)
    with pytest.raises(PlausibilityError, match=r"bad_model\.pt.*'state_dict\.prior\.0\.weight'"):
        load_model(bad)
    raw["kind"] = "gan"
    torch.save(raw, bad)
    with pytest.raises(PlausibilityError, match=r"bad_model\.pt.*'kind'"):
        load_model(bad)


def test_config_errors_name_file_and_key(tmp_path):
    path = tmp_path / "p.yaml"
    path.write_text("epochs: 3\ncvae:\n  zdim: 4\n")
    with pytest.raises(ConfigError, match=r"p\.yaml.*cvae\.zdim"):
        load_config(path, Config)
    path.write_text("batch_size: lots\n")
    with pytest.raises(ConfigError, match=r"p\.yaml.*batch_size"):
        load_config(path, Config)
    assert main(["pretrain", "plausibility", "--config", str(path)]) == 2
    with pytest.raises(ConfigError, match="kind"):
        resolve_config(None, {"kind": "gan"})
    with pytest.raises(ConfigError, match=r"lr must be a finite number > 0, got nan"):
        resolve_config(None, {"lr": float("nan")})
    with pytest.raises(ConfigError, match=r"val_fraction must be in \[0.0, 1.0\), got 1.0"):
        resolve_config(None, {"val_fraction": 1.0})


def test_shipped_yaml_config_loads():
    cfg = resolve_config(None, {})
    assert cfg.kind.value == "both" and cfg.cvae.features == cfg.ar.features
    assert resolve_config(None, {"data": "ngsim"}).data is cfg.data  # the old name still works


def test_cli_trains_and_installs_only_when_asked(data_file, tmp_path, capsys, monkeypatch):
    from marl_edit.plausibility import loading

    installed = tmp_path / "assets"
    monkeypatch.setattr(loading, "ASSETS", installed)
    args = [f"data_file={data_file}", "epochs=1", "batch_size=16", "val_fraction=0.25"]
    args.append(f"output={tmp_path / 'cli'}")
    small = ["data=file", "kind=ar", "progress=false", "ar.dim=16", "ar.heads=2", "ar.hidden=16"]
    small += ["ar.features.max_agents=4", "ar.features.max_lanes=4", "ar.features.lane_points=6"]
    assert main(["pretrain", "plausibility", *args, *small]) == 0
    out = capsys.readouterr().out
    assert "ar: " in out and "installed" not in out and not installed.exists()
    assert main(["pretrain", "plausibility", *args, *small, "--install", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    dest = installed / "plausibility_ar.pt"
    assert summary["models"]["ar"]["installed"] == str(dest)
    assert dest.read_bytes() == (tmp_path / "cli" / "plausibility_ar.pt").read_bytes()
    load_model(dest)


def test_checkpoint_round_trip_restores_model_optimizer_and_rng(tmp_path):
    model = torch.nn.Linear(3, 2)
    opt = torch.optim.Adam(model.parameters(), lr=0.1)
    model(torch.ones(1, 3)).sum().backward()
    opt.step()
    gen = torch.Generator().manual_seed(7)
    torch.rand(3, generator=gen)
    fp = {"lr": 0.1, "model": {"width": 2}}
    path = checkpoint.save(
        tmp_path / "ck.pt",
        name="lin",
        epoch=3,
        fingerprint=fp,
        model=model,
        optimizer=opt,
        generators={"g": gen},
        extra={"note": "x"},
    )
    ck = checkpoint.load(path, name="lin", fingerprint=fp)
    assert ck.epoch == 3 and ck.extra == {"note": "x"}
    model2, gen2 = torch.nn.Linear(3, 2), torch.Generator()
    opt2 = torch.optim.Adam(model2.parameters(), lr=0.1)
    ck.restore(model2, opt2, {"g": gen2})
    assert all(
        torch.equal(a, b) for a, b in zip(model.parameters(), model2.parameters(), strict=True)
    )
    assert torch.equal(torch.rand(4, generator=gen), torch.rand(4, generator=gen2))
    assert opt2.state_dict()["state"][0]["step"] == opt.state_dict()["state"][0]["step"]
    with pytest.raises(CheckpointError, match=r"ck\.pt.*field 'model\.width'"):
        checkpoint.load(path, name="lin", fingerprint={"lr": 0.1, "model": {"width": 4}})
    with pytest.raises(CheckpointError, match=r"ck\.pt.*field 'name' is 'lin'"):
        checkpoint.load(path, name="other", fingerprint=fp)
    with pytest.raises(CheckpointError, match=r"ck\.pt.*field 'rng\.h' is missing"):
        ck.restore(model2, opt2, {"h": gen2})


@pytest.mark.slow
def test_highway_fallback_without_real_data(tmp_path, monkeypatch):
    """No NGSIM data and no dataset: train on highway-env traffic instead (a few seconds)."""
    empty = tmp_path / "no-data"
    empty.mkdir()
    monkeypatch.setenv("MARL_EDIT_DATA", str(empty))
    monkeypatch.setenv("MARL_EDIT_CACHE", str(tmp_path / "cache"))
    cfg = _build(
        {
            "kind": "cvae",
            "data": "ngsim",
            "dataset": str(tmp_path / "missing-dataset"),
            "highway_n": 2,
            "epochs": 1,
            "val_fraction": 0.0,
            "output": str(tmp_path / "out"),
            "progress": False,
            "cvae": {**SMALL, "dim": 16, "heads": 2, "hidden": 32, "z_dim": 4},
        }
    )
    logs = []
    path = pretrain(cfg, progress=logs.append)[ModelKind.CVAE]
    assert any("highway-env" in s for s in logs)
    assert "highway-env" in torch.load(path, weights_only=True)["meta"]["trained_on"]
