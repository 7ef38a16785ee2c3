"""The editor learns: after a short PPO run (configs/editor_learn.yaml, the real rsl-rl runner
and hybrid policy) its mean final risk reward beats a uniform-random editor's on the same seeded
episodes by more than the seed-to-seed spread, over 3 seeds."""

import statistics

import torch

from marl_edit.cli import main
from marl_edit.edits.action import NUM_PARAMS
from marl_edit.env import EditorVecEnv, EnvConfig, RewardConfig
from marl_edit.evaluation.editors import editor_statistics
from marl_edit.models import editor_weights
from marl_edit.planners import IDMPlanner
from marl_edit.search import editors

SEEDS = (0, 1, 2)
EPISODES = 64


def test_trained_editor_beats_random_on_the_risk_reward(tmp_path, capsys):
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        trained, random = [], []
        for seed in SEEDS:
            out = tmp_path / f"s{seed}"
            argv = ["train", "--config", "configs/editor_learn.yaml", f"output={out}"]
            assert main([*argv, f"seed={seed}", f"env.seed={seed}", "--json"]) == 0
            capsys.readouterr()
            cfg = EnvConfig(
                pool="highway",
                pool_size=8,
                num_envs=16,
                max_edits=3,
                seed=100 + seed,  # evaluation episodes: other draws than training's
                reward=RewardConfig(use_collision=False, use_plausibility=False),
                keep_logs=True,
            )
            env = EditorVecEnv(cfg, IDMPlanner())
            actor, _ = editor_weights.load_actor(out / "editor.pt", env.get_observations())
            a = editor_statistics(env, editors.actor_editor(actor), EPISODES, 100 + seed)
            r = editor_statistics(env, editors.random_editor(NUM_PARAMS), EPISODES, 100 + seed)
            trained.append(a["mean_risk"])
            random.append(r["mean_risk"])
    finally:
        torch.set_num_threads(threads)
    gain = statistics.mean(trained) - statistics.mean(random)
    spread = max(statistics.pstdev(trained), statistics.pstdev(random))
    print(f"risk reward: trained {trained}, random {random}, gain {gain:.4f}, spread {spread:.4f}")
    assert gain > spread, (trained, random)
