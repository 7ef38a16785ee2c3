"""End-to-end: the real `marl-edit` CLI with tiny budgets, and its one-line errors."""

import json
import os
import subprocess
import sys

import pytest

from marl_edit.cli import JOBS, main
from marl_edit.config import ConfigError, load_config, parse_override
from marl_edit.jobs.choices import World
from marl_edit.jobs.simulate import Config as SimulateConfig


def _run(*args, env_cache):
    return subprocess.run(
        [sys.executable, "-m", "marl_edit.cli", *args],
        capture_output=True,
        text=True,
        env={**os.environ, "MARL_EDIT_CACHE": env_cache},
        timeout=300,
    )


def _one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    return lines[0]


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
    assert second.returncode == 0, second.stderr
    b = json.loads(second.stdout)
    for k in ("collision_rate", "collisions", "offroad_rate", "offroad"):
        assert a[k] == b[k]


def test_simulate_text_output_with_config_file_and_overrides(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("MARL_EDIT_CACHE", str(tmp_path))
    cfg = tmp_path / "sim.yaml"
    cfg.write_text(
        "world: highway\nn: 2\nseed: 1\nhorizon: 30\nworkers: 1\ncache: false\n"
        "traffic:\n  n_agents: 10\n  vehicles_count: [10, 12]\n"
    )
    # the flag beats the dotted override, which beats the file
    argv = ["simulate", "--config", str(cfg), "horizon=25", "--horizon", "20", "--quiet"]
    assert main([*argv, "traffic.n_agents=8"]) == 0
    out = capsys.readouterr().out
    assert "highway: 2 scenarios, seed 1" in out and "20 steps" in out
    assert "collision rate" in out and "off-road rate" in out


def test_unknown_key_in_file_is_named(tmp_path, capsys):
    cfg = tmp_path / "bad.yaml"
    cfg.write_text("traffic:\n  n_agnts: 3\n")
    assert main(["simulate", "--config", str(cfg)]) == 2
    err = _one_line(capsys.readouterr().err)
    assert "bad.yaml" in err and "traffic.n_agnts" in err


def test_bad_value_in_config_file_is_one_line(tmp_path, capsys):
    cfg = tmp_path / "sim.yaml"
    cfg.write_text("n: 4\nworkers: 0\n")
    assert main(["simulate", "--config", str(cfg)]) == 2
    err = _one_line(capsys.readouterr().err)
    assert "sim.yaml" in err and "workers must be >= 1, got 0" in err


def test_duplicate_key_in_config_file_is_refused(tmp_path, capsys):
    cfg = tmp_path / "dup.yaml"
    cfg.write_text("n: 4\nseed: 1\nn: 5\n")
    assert main(["check-config", "simulate", str(cfg)]) == 2
    err = _one_line(capsys.readouterr().err)
    assert "dup.yaml" in err and "duplicate key 'n' at line 3" in err


def test_invalid_yaml_is_one_line(tmp_path, capsys):
    cfg = tmp_path / "broken.yaml"
    cfg.write_text("world: [\n")
    assert main(["simulate", "--config", str(cfg)]) == 2
    err = _one_line(capsys.readouterr().err)
    assert "broken.yaml: not valid YAML" in err and "line 2" in err


@pytest.mark.parametrize(
    "text, needle",
    [
        ("world: moon\n", "world: unknown value 'moon'"),
        ("n: -3\n", "n must be >= 1"),
        ("n: many\n", "n: expected an integer"),
        ("seed: -1\n", "seed must be >= 0, got -1"),
        ("device: gpu\n", "device must be 'cpu', 'cuda', 'cuda:N' or 'mps', got 'gpu'"),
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


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["simulate", "--n", "0"], "n must be >= 1, got 0"),
        (["simulate", "--n", "x"], "--n: invalid literal for int()"),
        (["simulate", "--world", "moon"], "--world: invalid choice 'moon'"),
        (["simulate", "--bogus", "1"], "unrecognized arguments: --bogus"),
        (["simulate", "--traffic.density", "2", "1"], "density range is empty"),
        (["simulate", "--device", "tpu"], "device must be 'cpu', 'cuda', 'cuda:N' or 'mps'"),
        (["simulate", "n=zero"], "n: expected an integer, got 'zero'"),
        (["simulate", "--config"], "--config needs a YAML file"),
        (["simulate", "--config", "no/such.yaml"], "no/such.yaml: cannot read config"),
        (["data", "build", "--split", "test"], "--split: invalid choice 'test'"),
        (["pretrain", "anchors", "--k", "0"], "k must be >= 1, got 0"),
        (["pretrain", "plausibility", "epochs=many"], "epochs: expected an integer"),
        (["frobnicate"], "unknown command 'frobnicate'"),
    ],
)
def test_bad_command_line_is_one_line_exit_2(argv, needle, capsys):
    assert main(argv) == 2
    err = _one_line(capsys.readouterr().err)
    assert err.startswith("marl-edit: ") and needle in err


def test_dotted_override_unknown_key_is_named(capsys):
    assert main(["simulate", "traffic.vehicles_density=2", "--quiet"]) == 2
    err = _one_line(capsys.readouterr().err)
    assert "unknown key 'traffic.vehicles_density'" in err and "density" in err


def test_dotted_overrides_reach_the_config(capsys):
    argv = ["check-config", "simulate", "configs/simulate.yaml", "traffic.density=[1, 2]", "n=3"]
    assert main(argv) == 0
    cfg = json.loads(capsys.readouterr().out)
    assert cfg["traffic"]["density"] == [1.0, 2.0] and cfg["n"] == 3 and cfg["seed"] == 0


def test_an_override_right_after_json_is_an_override_not_a_value():
    from marl_edit.cli import _split

    args = _split(["--json", "n=3", "--out", "run=4"])
    assert args.json and args.overrides == [parse_override("n=3")]
    assert args.flags == ["--out", "run=4"]  # a flag's value is never an override


def test_device_cuda_is_refused_without_cuda(tmp_path, capsys, monkeypatch):
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)  # also on a GPU machine
    monkeypatch.setenv("MARL_EDIT_CACHE", str(tmp_path))
    assert main(["simulate", "--device", "cuda", "--n", "1", "--quiet"]) == 2
    err = _one_line(capsys.readouterr().err)
    assert "device: 'cuda' requested but CUDA is not available" in err
    assert not (tmp_path / "scenarios").exists(), "work started before the device check"


def test_help_lists_the_commands(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    for name in (*JOBS, "check-config"):
        assert name in out
    assert main([]) == 2
    assert "simulate" in capsys.readouterr().err


def test_job_summaries_are_the_first_docstring_line_of_each_config():
    for name, job in JOBS.items():
        assert job.module.startswith("marl_edit.jobs."), name
        assert job.summary == (job.config.__doc__ or "").strip().splitlines()[0], name
        assert callable(job.run) and callable(job.report), name
        assert job.default_config is None or job.default_config.suffix == ".yaml", name


LOADED = """
import json, sys
heavy = [m for m in ("torch", "scipy", "botorch") if m in sys.modules]
jobs = sorted(m for m in sys.modules if m.startswith("marl_edit.jobs."))
print(json.dumps({"heavy": heavy, "jobs": jobs}))
"""
"""Prints which heavy libraries and job modules the interpreter has imported."""


def _loaded_after(code: str) -> dict:
    """``{"heavy": [...], "jobs": [...]}`` imported by a fresh interpreter that ran ``code``."""
    r = subprocess.run(
        [sys.executable, "-c", code + LOADED], capture_output=True, text=True, timeout=300
    )
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1])


def _main_quietly(*argv: str) -> str:
    """Code that runs ``main(argv)`` with its stdout dropped and checks its exit code is 0."""
    return (
        "import contextlib, io\nfrom marl_edit.cli import main\n"
        f"with contextlib.redirect_stdout(io.StringIO()):\n    assert main({list(argv)!r}) == 0\n"
    )


def test_importing_the_cli_imports_no_job_and_no_torch():
    assert _loaded_after("import marl_edit.cli") == {"heavy": [], "jobs": []}


def test_top_level_help_imports_no_job():
    assert _loaded_after(_main_quietly("--help")) == {"heavy": [], "jobs": []}


def test_stress_help_in_a_subprocess_lists_its_flags(tmp_path):
    r = _run("stress", "--help", env_cache=str(tmp_path))
    assert r.returncode == 0, r.stderr
    assert "--planner" in r.stdout and "--recording.mode" in r.stdout and "--json" in r.stdout


def test_stress_help_builds_no_config_and_imports_no_torch():
    """``stress --help`` over the bare defaults builds no ``Config`` (its planner check would
    build the IDM planner, and so import torch): the 2 s budget of ``marl-edit stress --help``."""
    assert _loaded_after(_main_quietly("stress", "--help"))["heavy"] == []


def test_help_with_a_config_file_or_override_shows_their_values(tmp_path, capsys):
    def episodes_default() -> str:
        out = " ".join(capsys.readouterr().out.split())  # rich wraps and boxes the lines
        return out.partition("Stressed editing episodes. (default: ")[2].partition(")")[0]

    cfg = tmp_path / "stress.yaml"
    cfg.write_text("episodes: 7\n")
    assert main(["stress", "--config", str(cfg), "--help"]) == 0
    assert episodes_default() == "7"
    assert main(["stress", "episodes=9", "--help"]) == 0
    assert episodes_default() == "9"
    assert main(["stress", "--help"]) == 0
    assert episodes_default() == "128"


def test_simulate_help_shows_flags_defaults_and_units(capsys):
    assert main(["simulate", "--help"]) == 0
    out = capsys.readouterr().out
    for flag in ("--world", "--n", "--seed", "--horizon", "--device", "--workers", "--reactive"):
        assert flag in out
    assert "--no-cache" in out and "--quiet" in out and "--traffic.n-agents" in out
    assert "(default: 64)" in out and "(0.1 s each)" in out and "[m/s]" in out
    assert "--config FILE.yaml" in out and "--json" in out


def test_data_build_help_keeps_its_flags(capsys):
    assert main(["data", "build", "--help"]) == 0
    out = capsys.readouterr().out
    for flag in ("--source", "--path", "--split", "--out", "--world", "--n", "--force"):
        assert flag in out
    assert "--window.stride" in out


def test_check_config_each_shipped_config(capsys):
    for argv in (
        ["check-config", "simulate", "configs/simulate.yaml"],
        ["check-config", "configs/simulate.yaml"],
        ["check-config", "data", "build", "configs/data.yaml"],
        ["check-config", "pretrain anchors", "configs/anchors.yaml"],
        ["check-config", "pretrain", "plausibility", "configs/plausibility.yaml"],
    ):
        assert main(argv) == 0, argv
        assert isinstance(json.loads(capsys.readouterr().out), dict)


def test_check_config_of_another_job_refuses_its_keys(capsys):
    assert main(["check-config", "data", "build", "configs/simulate.yaml"]) == 2
    err = _one_line(capsys.readouterr().err)
    assert "configs/simulate.yaml" in err and "unknown key" in err


def test_unwritable_out_is_one_line(tmp_path, capsys):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    out = blocker / "sub" / "anchors.pt"
    assert main(["pretrain", "anchors", "--out", str(out)]) == 2
    err = _one_line(capsys.readouterr().err)
    assert "out" in err and str(out) in err and "is not a folder" in err
    assert main(["data", "build", "--source", "highway", "--n", "1", "--out", str(out)]) == 2
    err = _one_line(capsys.readouterr().err)
    assert str(out) in err


def test_a_full_disk_while_writing_is_one_line_and_leaves_no_folder(tmp_path, capsys, monkeypatch):
    """An OSError without a file name (ENOSPC from a write) is one line, not a traceback, and
    the stress folder the run made is removed (it wrote nothing)."""
    import errno

    from marl_edit.evaluation import stress

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(stress.StressRun, "drive_bases", full)
    out = tmp_path / "s"
    assert main(["stress", "--out", str(out), "--quiet", "--episodes", "2"]) == 2
    assert _one_line(capsys.readouterr().err) == "marl-edit: error: No space left on device"
    assert not out.exists()


def test_module_entry_point_and_exit_code(tmp_path):
    r = _run("simulate", "--n", "0", env_cache=str(tmp_path))
    assert r.returncode == 2 and _one_line(r.stderr).endswith("(see marl-edit simulate --help)")
    assert "Traceback" not in r.stderr


@pytest.mark.data
def test_pretrain_commands_write_loadable_files(tmp_path, capsys, monkeypatch):
    import torch

    from marl_edit.plausibility import load_model
    from marl_edit.risk import load_prototypes
    from marl_edit.sources.commonroad import default_data_dir

    if default_data_dir() is None:
        pytest.skip("NGSIM data not found; set MARL_EDIT_DATA")
    from marl_edit.sources.highway import default_cache_dir

    built = default_cache_dir() / "datasets" / "ngsim-train"
    cache = tmp_path / "cache"
    if (built / "manifest.json").is_file():  # built by an earlier test: 30 s not spent again
        (cache / "datasets").mkdir(parents=True)
        (cache / "datasets" / "ngsim-train").symlink_to(built, target_is_directory=True)
    monkeypatch.setenv("MARL_EDIT_CACHE", str(cache))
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


def test_a_flag_value_with_an_equals_sign_is_not_an_override():
    from marl_edit.cli import _split
    from marl_edit.jobs import data_build

    args = _split(["--out", "run=3", "n=4", "--force", "seed=2", "--json"], data_build.Config)
    assert args.flags == ["--out", "run=3", "--force"] and args.json
    assert args.overrides == [("n", 4), ("seed", 2)]
