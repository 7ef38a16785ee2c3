"""CoTrainer's step hooks: an editor hook sees every editor step's ``StepResult`` (all B rows),
a planner hook every planner step's (rewards, dones, extras); what they see adds up to the
round's history row. One round of the CI config."""

from pathlib import Path

import torch

from marl_edit import checkpoint
from marl_edit.config import load_config
from marl_edit.jobs import cotrain
from marl_edit.training.cotrain import CoTrainer

CI = Path(__file__).resolve().parents[2] / "configs" / "cotrain_ci.yaml"


def test_hooks_see_every_step_and_add_up_to_the_history(tmp_path):
    cfg = load_config(
        CI,
        cotrain.Config,
        [
            ("rounds", 1),
            ("heldout_episodes", 2),
            ("output", str(tmp_path)),
            ("progress", False),
            ("env.pool_size", 8),  # not 64: a cold scenario cache generates the pool
        ],
    )
    editor_steps, planner_steps = [], []

    def on_editor(res):
        editor_steps.append(
            (res.reward.shape, res.finished.clone(), res.collided.clone(), res.final_scenario)
        )

    def on_planner(rewards, dones, extras):
        planner_steps.append((rewards.shape, dones.clone(), set(extras)))

    fp = checkpoint.fingerprint(cfg, exclude=cotrain.NOT_FINGERPRINTED)
    trainer = CoTrainer(
        cfg,
        tmp_path,
        tmp_path / "checkpoint-cotrain.pt",
        fp,
        editor_hooks=(on_editor,),
        planner_hooks=(on_planner,),
    )
    assert not editor_steps and not planner_steps  # the measurements before are not hooked
    row = trainer.train_round(0)

    # every step of the round, every row of each step
    assert len(editor_steps) == cfg.editor_iterations * cfg.editor_ppo.num_steps_per_env
    assert all(shape == (cfg.env.num_envs,) for shape, *_ in editor_steps)
    assert len(planner_steps) == cfg.planner_iterations * cfg.planner_ppo.num_steps_per_env
    assert all(shape == (cfg.planner_num_envs,) for shape, *_ in planner_steps)
    assert all({"time_outs", "log"} <= keys for *_, keys in planner_steps)

    # what the hooks saw is what the round counted
    finished = sum(f.numel() for _, f, _, _ in editor_steps)
    assert finished > 0 and row["editor_episodes"] == finished
    collided = sum(int(c[f].sum()) for _, f, c, _ in editor_steps)
    assert row["editor_collision"] == round(collided / finished, 4)
    for _, f, _, final in editor_steps:
        assert (final is None) == (f.numel() == 0)
        assert final is None or final.batch_size == f.numel()
    drives = sum(int(d.sum()) for _, d, _ in planner_steps)
    assert row["planner_drives"] == drives
    # the editor env's planner drives with the planner learner's own actor
    assert trainer.live.actor is trainer.planner_runner.alg.actor
    assert torch.load(tmp_path / "checkpoint-cotrain.pt", weights_only=True)["epoch"] == 1
