"""``marl-edit pretrain planner-ppo`` end to end on the CI config: real rsl-rl PPO in our
simulator on highway-env reset states; the same seed gives the same weights bit for bit; a rerun
on the same folder resumes; a checkpoint of another config is refused."""

import json
from pathlib import Path

import pytest
import torch

from marl_edit.cli import main
from marl_edit.planners import ppo

CI = str(Path(__file__).resolve().parents[2] / "configs" / "planner_ppo.ci.yaml")


def train(out, *extra):
    assert main(["pretrain", "planner-ppo", "--config", CI, f"output={out}", "--json", *extra]) == 0


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory):
    a, b = tmp_path_factory.mktemp("a"), tmp_path_factory.mktemp("b")
    train(a)
    train(b)
    return a, b


def test_same_seed_same_weights_bit_for_bit(two_runs):
    a, b = (torch.load(p / "planner_ppo.pt", weights_only=True) for p in two_runs)
    assert a["state_dict"].keys() == b["state_dict"].keys()
    assert all(torch.equal(v, b["state_dict"][k]) for k, v in a["state_dict"].items())
    assert a["state_dict"]["obs_normalizer.count"] > 0  # the normaliser saw the rollouts


def test_summary_and_weights_are_usable(two_runs):
    out = two_runs[0]
    s = json.loads((out / "summary.json").read_text())
    assert [h["iteration"] for h in s["history"]] == [1, 2]
    assert s["decisions"] == 2 * 4 * 4 and s["eval_our_sim"]["episodes"] == 2
    assert 0.0 <= s["eval_our_sim"]["collision_rate"] <= 1.0
    planner = ppo.PPOPlanner.from_file(out / "planner_ppo.pt")
    assert planner.decision_period == 10 and planner.obs_dim == 25
    assert s["installed"] is None  # no --install: the shipped weights are untouched


def test_a_rerun_resumes_and_another_config_is_refused(two_runs, capsys):
    out = two_runs[1]
    train(out, "iterations=3")
    s = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert s["resumed_from"] == 2 and [h["iteration"] for h in s["history"]] == [1, 2, 3]
    assert main(["pretrain", "planner-ppo", "--config", CI, f"output={out}", "seed=1"]) == 2
    assert "different config (field 'seed')" in capsys.readouterr().err


def test_bad_config_is_one_clear_error(tmp_path, capsys):
    assert (
        main(["pretrain", "planner-ppo", "--config", CI, f"output={tmp_path}", "envs=[foo-v0]"])
        == 2
    )
    assert "envs: unknown env id 'foo-v0'" in capsys.readouterr().err
