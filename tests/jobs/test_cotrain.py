"""``marl-edit cotrain`` end to end on the CI config: the editor (shipped weights) and the shipped
``ppo`` planner learn in turn; the outputs are written and load with ``weights_only=True``; the
same seed gives the same planner bit for bit; a rerun after a finished round resumes exactly
(the same weights as an uninterrupted run); another config is refused; a bad value is one line
naming the field."""

import json
from pathlib import Path

import pytest
import torch

from marl_edit.cli import main
from marl_edit.jobs import cotrain
from marl_edit.models import editor_weights
from marl_edit.planners import ppo
from marl_edit.scenario import io as scenario_io

CI = str(Path(__file__).resolve().parents[2] / "configs" / "cotrain_ci.yaml")


SMALL_POOL = "env.pool_size=8"
"""8 base scenes, not the config's 64: a cold scenario cache (CI's) generates the training and
the held-out pools at about 2 s a scene; 8 still fill the 8 envs and the 8 held-out episodes."""


def cotrain_cli(out, *extra) -> int:
    return main(["cotrain", "--config", CI, f"output={out}", "--json", SMALL_POOL, *extra])


def planner_state(out: Path) -> dict:
    return torch.load(out / "planner_ppo.pt", weights_only=True)["state_dict"]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    torch.set_num_threads(1)
    a, b, c = (tmp_path_factory.mktemp(x) for x in "abc")
    assert cotrain_cli(a) == 0
    assert cotrain_cli(b) == 0
    assert cotrain_cli(c, "rounds=1") == 0  # then resumed in a test below
    return a, b, c


def test_files_report_and_checkpoints(runs):
    out = runs[0]
    rep = json.loads((out / "report.json").read_text())
    assert (rep["format"], rep["version"]) == (cotrain.REPORT_FORMAT, 1)
    assert rep["rounds"] == 2 and [h["round"] for h in rep["history"]] == [1, 2]
    for when in ("before", "after"):
        for part in ("heldout", "normal"):
            m = rep[when][part]
            for key in ("collision", "at_fault"):
                r = m[key]
                assert r["n"] > 0 and 0.0 <= r["rate"] <= 1.0
                lo, hi = r["ci95"]
                assert 0.0 <= lo <= r["rate"] <= hi <= 1.0
            assert isinstance(m["mean_speed"], float) and m["mean_speed"] > 0
    assert rep["before"]["heldout"]["at_fault"]["n"] == 8  # heldout_episodes
    assert rep["before"]["normal"]["collision"]["n"] == 4  # normal_episodes
    assert set(rep["criteria"]) >= {"heldout_at_fault_reduction_ge_20pct", "all"}
    assert all(isinstance(v, float) for v in rep["seconds"].values())
    assert "at-fault rate" in (out / "report.md").read_text()
    # checkpoints: plain data
    ck = torch.load(out / "checkpoint-cotrain.pt", weights_only=True)
    assert ck["name"] == "cotrain" and ck["epoch"] == 2
    ppo.PPOPlanner.from_file(out / "planner_ppo.pt")
    assert editor_weights.load(out / "editor.pt")["iteration"] == 1  # 2 rounds x 1 iteration
    suite = scenario_io.load(out / cotrain.SUITE_FILE)
    assert suite.batch_size == 8
    assert any((out / "tb" / "editor").glob("events.*"))
    assert any((out / "tb" / "planner").glob("events.*"))
    assert not any((out / "tb").glob("*/model_*.pt"))  # no pickled rsl-rl saves


def test_same_seed_same_planner_bit_for_bit(runs):
    a, b = planner_state(runs[0]), planner_state(runs[1])
    assert a.keys() == b.keys()
    assert all(torch.equal(v, b[k]) for k, v in a.items())
    shipped = ppo.load_weights(ppo.SHIPPED)["state_dict"]
    assert any(not torch.equal(v, shipped[k]) for k, v in a.items())  # it did learn


def test_resume_continues_after_the_last_round(runs, capsys):
    out = runs[2]
    capsys.readouterr()
    assert cotrain_cli(out, "rounds=2") == 0
    rep = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rep["resumed_from_round"] == 1 and [h["round"] for h in rep["history"]] == [1, 2]
    assert torch.load(out / "checkpoint-cotrain.pt", weights_only=True)["epoch"] == 2
    full, resumed = planner_state(runs[0]), planner_state(out)
    assert all(torch.equal(v, resumed[k]) for k, v in full.items())  # resume is exact
    assert cotrain_cli(out, "seed=1") == 2
    assert "different config (field 'seed')" in capsys.readouterr().err


def test_bad_value_is_one_line_naming_the_field(tmp_path, capsys):
    assert cotrain_cli(tmp_path, "base_share=1.5") == 2
    err = capsys.readouterr().err.strip()
    assert "base_share" in err and "1.5" in err and len(err.splitlines()) == 1
    assert cotrain_cli(tmp_path, "heldout_seed=0") == 2  # env.seed 0: a training round's seed
    assert "heldout_seed" in capsys.readouterr().err


def test_mixed_planner_env_concatenates_its_envs():
    from marl_edit.env.mixed import MixedPlannerEnv
    from marl_edit.training.planner import highway_planner_env

    def planner_env(num_envs, horizon, seed):
        return highway_planner_env(
            ("highway-v0",),
            pool_size=2,
            pool_seed=100_000,
            num_envs=num_envs,
            horizon=horizon,
            decision_period=10,
            seed=seed,
        )

    env = MixedPlannerEnv([planner_env(2, 20, 0), planner_env(3, 10, 1)])
    assert env.num_envs == 5 and env.max_episode_length == 20
    obs = env.reset(seed=4)
    assert obs["policy"].shape[0] == 5
    _, r, d, ex = env.step(torch.ones(5, 1))  # IDLE
    assert r.shape == (5,) and d.shape == (5,) and ex["time_outs"].shape == (5,)
    assert env.episode_length_buf.tolist() == [10, 10, 0, 0, 0]  # b timed out after 10 steps
    assert float(ex["log"]["episode/time_out"]) == 1.0  # only b's drives ended
