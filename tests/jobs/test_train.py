"""marl-edit train: the real rsl-rl OnPolicyRunner on the EditorVecEnv with the hybrid policy,
tiny budgets: summary, TensorBoard scalars, weights_only checkpoints, resume, determinism."""

import json

import pytest
import torch

from marl_edit.cli import JOBS, main
from marl_edit.config import load_config
from marl_edit.jobs import train
from marl_edit.models import editor_weights

CI = "configs/editor_ci.yaml"


def run_train(tmp_path, capsys, name, *extra):
    out = tmp_path / name
    assert main(["train", "--config", CI, f"output={out}", "--json", *extra]) == 0
    return json.loads(capsys.readouterr().out), out


def test_ci_config_trains_writes_tensorboard_and_loadable_checkpoints(tmp_path, capsys):
    s, out = run_train(tmp_path, capsys, "a")
    assert s["iterations"] == 2 and s["last_iteration"] == 1 and s["resumed_from"] is None
    assert s["last"]["episodes"] > 0 and 0.0 <= s["last"]["collision"] <= 1.0
    ck = torch.load(out / "editor.pt", weights_only=True)  # plain data: no pickle needed
    assert ck["format"] == editor_weights.FORMAT and ck["iteration"] == 1
    assert (out / "checkpoints" / "editor_0.pt").is_file()
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    ev = EventAccumulator(str(out / "tb"))
    ev.Reload()
    tags = set(ev.Tags()["scalars"])
    for tag in (
        "Policy/entropy_meta",
        "Policy/entropy_pointer",
        "Policy/entropy_params",
        "Editor/collision",
        "Editor/n_safe",
        "Editor/solvable",
        "Performance/steps_per_second",
    ):
        assert tag in tags, (tag, sorted(tags))
    assert any(t.endswith("action/op_perturb") for t in tags), sorted(tags)
    assert any("reward/plausibility" in t for t in tags), sorted(tags)
    assert len(ev.Scalars("Editor/n_safe")) == 2


def test_same_seed_same_weights_and_resume_continues_the_count(tmp_path, capsys):
    a, out_a = run_train(tmp_path, capsys, "a")
    b, out_b = run_train(tmp_path, capsys, "b")
    wa = torch.load(out_a / "editor.pt", weights_only=True)["actor"]
    wb = torch.load(out_b / "editor.pt", weights_only=True)["actor"]
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    r, out_r = run_train(tmp_path, capsys, "r", f"resume={out_a / 'editor.pt'}", "iterations=1")
    assert r["resumed_from"] == 1 and r["last_iteration"] == 2
    ck = torch.load(out_r / "editor.pt", weights_only=True)
    assert ck["iteration"] == 2 and any(not torch.equal(ck["actor"][k], wa[k]) for k in wa)


def test_a_second_run_into_a_trained_output_is_refused_and_loses_nothing(tmp_path, capsys):
    _, out = run_train(tmp_path, capsys, "a")
    before = (out / "editor.pt").read_bytes()
    assert main(["train", "--config", CI, f"output={out}"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "editor.pt" in err[0] and "resume" in err[0]
    assert (out / "editor.pt").read_bytes() == before


def test_resume_with_another_env_config_is_one_line(tmp_path, capsys):
    _, out = run_train(tmp_path, capsys, "a")
    argv = ["train", "--config", CI, f"output={tmp_path / 'x'}", f"resume={out / 'editor.pt'}"]
    assert main([*argv, "env.max_edits=4"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "env.max_edits" in err[0]


def test_every_editor_config_validates(capsys):
    from pathlib import Path

    names = sorted(p.name for p in Path("configs").glob("editor_*.yaml"))
    assert {
        "editor_highway.yaml",
        "editor_merge.yaml",
        "editor_intersection.yaml",
        "editor_ngsim.yaml",
        "editor_ci.yaml",
        "editor_m0.yaml",
        "editor_m3.yaml",
    } <= set(names)
    for name in names:
        cfg = load_config(Path("configs") / name, train.Config, [])
        assert isinstance(cfg, train.Config)
    assert JOBS["train"].config is train.Config


@pytest.mark.parametrize(
    "bad", ["iterations=0", "ppo.schedule=cosine", "policy.encoder_path=/nope.pt"]
)
def test_bad_train_config_is_one_line(bad, capsys):
    assert main(["train", "--config", CI, bad]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


def test_slim_copy_keeps_only_the_actor_and_still_drives_generate(tmp_path, capsys):
    _, out = run_train(tmp_path, capsys, "a")
    slim = editor_weights.slim(out / "editor.pt", tmp_path / "slim.pt")
    ck = torch.load(slim, weights_only=True)
    assert ck["critic"] == {} and ck["optimizer"] == {} and ck["actor"]
    assert slim.stat().st_size < (out / "editor.pt").stat().st_size
    argv = ["generate", "--checkpoint", str(slim), "--n", "3", "--out", str(tmp_path / "g")]
    assert main([*argv, "--quiet", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["n"] == 3


def test_shipped_editor_loads_when_present(capsys):
    from marl_edit.search.editors import SHIPPED_EDITOR

    path = SHIPPED_EDITOR
    assert path.is_file(), f"the package ships {path}"
    ck = editor_weights.load(path)
    assert path.stat().st_size < 5_000_000 and ck["planner"] == "idm"
    assert ck["env"]["pool"] == "highway"
    assert main(["play", "--editor", "default", "--episodes", "1", "--quiet", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["editor"] == "default"


def test_init_starts_from_a_checkpoints_weights_at_iteration_zero(tmp_path, capsys):
    a, out_a = run_train(tmp_path, capsys, "a")
    wa = torch.load(out_a / "editor.pt", weights_only=True)
    r, out_r = run_train(tmp_path, capsys, "i", f"init={out_a / 'editor.pt'}", "iterations=1")
    assert r["init"] == str(out_a / "editor.pt") and r["resumed_from"] is None
    ck = torch.load(out_r / "editor.pt", weights_only=True)
    assert ck["iteration"] == 0
    # one PPO iteration moved the weights, but from A's (not from a fresh draw): close to A's
    fresh, out_f = run_train(tmp_path, capsys, "f", "iterations=1")
    wf = torch.load(out_f / "editor.pt", weights_only=True)["actor"]
    k = next(k for k in wa["actor"] if k.endswith("param_head.weight"))
    d_init = (ck["actor"][k] - wa["actor"][k]).abs().max()
    d_fresh = (wf[k] - wa["actor"][k]).abs().max()
    assert not torch.equal(ck["actor"][k], wa["actor"][k]) and d_init < d_fresh, (d_init, d_fresh)


def test_init_with_another_policy_or_with_resume_is_one_line(tmp_path, capsys):
    _, out = run_train(tmp_path, capsys, "a")
    argv = ["train", "--config", CI, f"output={tmp_path / 'x'}", f"init={out / 'editor.pt'}"]
    assert main([*argv, "policy.hidden_dims=[8]"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "policy.hidden_dims" in err[0]
    assert main([*argv, f"resume={out / 'editor.pt'}"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "init and resume" in err[0]
    assert not (tmp_path / "x" / "editor.pt").exists()
