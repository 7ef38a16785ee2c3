"""End-to-end: the real `marl-edit` CLI with tiny budgets, and its config errors."""

import json
import subprocess
import sys

import pytest

from marl_edit.cli import main
from marl_edit.config import ConfigError, SimulateConfig, World, load_config


def _run(*args, env_cache):
    return subprocess.run(
        [sys.executable, "-m", "marl_edit.cli", *args],
        capture_output=True,
        text=True,
        env={**__import__("os").environ, "MARL_EDIT_CACHE": env_cache},
        timeout=300,
    )


def test_simulate_json_is_deterministic_and_uses_the_cache(tmp_path):
    args = [
        "simulate",
        "--world",
        "merge",
        "--n",
        "3",
        "--seed",
        "4",
        "--workers",
        "1",
        "--json",
        "--quiet",
    ]
    first = _run(*args, env_cache=str(tmp_path))
    assert first.returncode == 0, first.stderr
    a = json.loads(first.stdout)
    assert a["world"] == "merge" and a["scenarios"] == 3 and a["horizon_steps"] == 50
    assert 0.0 <= a["collision_rate"] <= 1.0 and a["collisions"] == round(a["collision_rate"] * 3)
    assert list(tmp_path.glob("scenarios/merge-*.scn.safetensors"))
    second = _run(*args, env_cache=str(tmp_path))
    b = json.loads(second.stdout)
    for k in ("collision_rate", "collisions", "offroad_rate", "offroad"):
        assert a[k] == b[k]


def test_simulate_text_output_with_config_file(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("MARL_EDIT_CACHE", str(tmp_path))
    cfg = tmp_path / "sim.yaml"
    cfg.write_text(
        "world: highway\nn: 2\nseed: 1\nhorizon: 20\nworkers: 1\ncache: false\n"
        "traffic:\n  n_agents: 10\n  vehicles_count: [10, 12]\n"
    )
    assert main(["simulate", "--config", str(cfg), "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "highway: 2 scenarios, seed 1" in out and "20 steps" in out
    assert "collision rate" in out and "off-road rate" in out


def test_unknown_key_is_named(tmp_path, capsys):
    cfg = tmp_path / "bad.yaml"
    cfg.write_text("traffic:\n  n_agnts: 3\n")
    assert main(["simulate", "--config", str(cfg)]) == 2
    err = capsys.readouterr().err
    assert "bad.yaml" in err and "traffic.n_agnts" in err


@pytest.mark.parametrize(
    "text, needle",
    [
        ("world: moon\n", "world: unknown value 'moon'"),
        ("n: -3\n", "n must be >= 1"),
        ("n: many\n", "n: expected an integer"),
        ("traffic:\n  density: [2.0, 1.0]\n", "density range is empty"),
        ("horizon: 500\n", "horizon must be in [1, traffic.future_steps=50]"),
        ("- a\n- b\n", "top level must be a mapping"),
        ("world: [\n", "not valid YAML"),
    ],
)
def test_config_errors_name_the_file_and_key(tmp_path, text, needle):
    cfg = tmp_path / "c.yaml"
    cfg.write_text(text)
    with pytest.raises(ConfigError) as e:
        load_config(cfg, SimulateConfig)
    assert "c.yaml" in str(e.value) and needle in str(e.value)


def test_shipped_config_loads():
    cfg = load_config("configs/simulate.yaml", SimulateConfig)
    assert cfg.world is World.HIGHWAY and cfg.traffic.n_agents == 30


def test_bad_flag_value_exits_cleanly(capsys):
    assert main(["simulate", "--n", "0"]) == 2
    assert "n must be >= 1" in capsys.readouterr().err


@pytest.mark.data
def test_pretrain_commands_write_loadable_files(tmp_path, capsys, monkeypatch):
    import torch

    from marl_edit.plausibility.base import load_model
    from marl_edit.risk import load_prototypes
    from marl_edit.sources.commonroad import default_data_dir

    if default_data_dir() is None:
        pytest.skip("NGSIM data not found; set MARL_EDIT_DATA")
    monkeypatch.setenv("MARL_EDIT_CACHE", str(tmp_path / "cache"))
    assert main(["pretrain", "anchors", "--k", "4", "--out", str(tmp_path / "a.pt")]) == 0
    assert load_prototypes(tmp_path / "a.pt").shape == (4, 50, 3)
    args = [
        "pretrain",
        "plausibility",
        "kind=cvae",
        "epochs=1",
        "max_samples=64",
        "progress=false",
        f"output={tmp_path / 'pp'}",
    ]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "cvae:" in out and "installed" not in out
    model = load_model(tmp_path / "pp" / "plausibility_cvae.pt")
    assert isinstance(model, torch.nn.Module)
    assert main(["pretrain", "plausibility", "epochs=many"]) == 2
