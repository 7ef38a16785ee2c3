"""Credit for new kinds of failure (``env.novelty``): cluster keys of failing drives, the
archive's decaying credit, the env's collision term scaled by it, and the archive kept across
a training checkpoint and its resume."""

import json
from pathlib import Path

import pytest
import torch

from marl_edit.edits.action import NUM_PARAMS, HybridAction
from marl_edit.env import EnvConfig, RewardConfig
from marl_edit.env.core import EditorCore
from marl_edit.env.novelty import NoveltyArchive, keys
from marl_edit.errors import MarlEditError
from marl_edit.planners import load
from marl_edit.scenario import Scenario
from marl_edit.search.editors import random_editor
from marl_edit.sim import rollout
from marl_edit.sources.synthetic import AgentSpec, make_scenario
from marl_edit.testing.planners import ConstantActionPlanner

ROOT = Path(__file__).resolve().parents[2]
SPEEDING = f"{ROOT / 'tests' / 'planners' / 'plugins' / 'speeding.py'}:Speeding"


def test_keys_name_each_failure_and_none_where_no_collision():
    stopped = make_scenario([AgentSpec(0.0, 4.0, speed=15.0), AgentSpec(40.0, 4.0)], steps=61)
    free = make_scenario([AgentSpec(0.0, 4.0, speed=15.0), AgentSpec(-40.0, 8.0)], steps=61)
    batch = Scenario.stack([stopped, free])
    drive = rollout(batch, ConstantActionPlanner([0.0, 0.0]))
    assert keys(batch, drive) == ["lead_stopped|at fault|car|ahead, lane +0|10-20 m/s", None]


def test_the_archive_credits_a_cluster_less_each_time_and_round_trips():
    a = NoveltyArchive(0.5)
    assert a.credit(["x", None, "x", "y", "x"]) == [1.0, 1.0, 0.5, 1.0, 0.25]
    assert a.clusters == 2 and a.counts == {"x": 3, "y": 1}
    b = NoveltyArchive.from_state(json.loads(json.dumps(a.state())))
    assert b.credit(["y"]) == [0.5] and b.decay == 0.5
    floored = NoveltyArchive(0.5, floor=0.25)
    assert floored.credit(["x", "x", "x"]) == [1.0, 0.625, 0.4375]


def test_the_decay_and_floor_must_be_in_zero_one():
    for bad in (0.0, 1.5, float("nan"), -1.0):
        with pytest.raises(MarlEditError, match="novelty_decay"):
            RewardConfig(novelty_decay=bad)
    for bad in (1.5, float("nan"), -0.1):
        with pytest.raises(MarlEditError, match="novelty_floor"):
            RewardConfig(novelty_floor=bad)


def _episodes(decay: float, steps: int = 12):
    cfg = EnvConfig(
        pool="highway",
        pool_size=4,
        num_envs=8,
        max_edits=3,
        seed=0,
        reward=RewardConfig(novelty_decay=decay, use_plausibility=False),
    )
    core = EditorCore(cfg, load(SPEEDING))
    editor, g = random_editor(NUM_PARAMS), torch.Generator().manual_seed(0)
    obs, out = core.observation(), []
    for _ in range(steps):
        a = editor(obs, g)
        res = core.step(HybridAction(a[:, 0].long(), a[:, 1].long(), a[:, 2:]))
        out.append(res)
        obs = core.observation()
    return core, out


def test_the_env_scales_the_collision_term_of_a_cluster_found_before():
    """Same seeds with and without the decay: the same episodes and outcomes; the collision
    term of each rewarded failure is w_col * decay ** (its cluster's earlier count), and the
    archive counts every rewarded failure."""
    plain_core, plain = _episodes(1.0)
    core, decayed = _episodes(0.5)
    assert plain_core.novelty is None and core.novelty is not None
    rewarded, repeats = 0, 0
    seen: dict[str, int] = {}
    for a, b in zip(plain, decayed, strict=True):
        assert torch.equal(a.finished, b.finished) and torch.equal(a.collided, b.collided)
        rows = b.finished.tolist()
        if not rows:
            continue
        found = keys(b.final_scenario, b.final_rollout)
        for r, k in zip(rows, found, strict=True):
            full, got = float(a.terms["collision"][r]), float(b.terms["collision"][r])
            if full == 0.0:
                assert got == 0.0
                continue
            n = seen.get(k, 0)
            assert got == pytest.approx(full * 0.5**n)
            seen[k] = n + 1
            rewarded += 1
            repeats += n > 0
    assert rewarded > 0 and repeats > 0, "the seeded run repeats a cluster"
    assert sum(core.novelty.counts.values()) == rewarded and core.novelty.counts == seen


def test_a_training_checkpoint_keeps_the_archive_and_a_resume_continues_it(tmp_path, capsys):
    from marl_edit.cli import main

    ci = ROOT / "configs" / "editor_ci.yaml"
    out = tmp_path / "a"
    argv = ["train", "--config", str(ci), f"output={out}", f"planner={SPEEDING}"]
    assert main([*argv, "env.reward.novelty_decay=0.5", "--json"]) == 0
    ck = torch.load(out / "editor.pt", weights_only=True)
    counts = ck["novelty"]["counts"]
    assert ck["novelty"]["decay"] == 0.5 and sum(counts.values()) > 0
    resumed = tmp_path / "r"
    argv = ["train", "--config", str(ci), f"output={resumed}", f"planner={SPEEDING}"]
    argv += [f"resume={out / 'editor.pt'}", "iterations=1", "env.reward.novelty_decay=0.5"]
    assert main([*argv, "--json"]) == 0
    again = torch.load(resumed / "editor.pt", weights_only=True)["novelty"]["counts"]
    assert all(again.get(k, 0) >= v for k, v in counts.items())  # continued, not restarted
    assert sum(again.values()) > sum(counts.values())
    # without the decay no archive is kept, and a resume that asks for one is refused by name
    plain = tmp_path / "p"
    assert main(["train", "--config", str(ci), f"output={plain}", "--json"]) == 0
    assert torch.load(plain / "editor.pt", weights_only=True)["novelty"] is None
    capsys.readouterr()
    argv = ["train", "--config", str(ci), f"output={tmp_path / 'x'}", "iterations=1"]
    argv += [f"resume={plain / 'editor.pt'}", "env.reward.novelty_decay=0.5"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "novelty" in err and "Traceback" not in err
