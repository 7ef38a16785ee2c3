"""``marl-edit pretrain planner-il``: the CI config end to end through the CLI, same seed ->
same weights bit for bit, exact resume, install into a redirected asset path, and the
augmentation's micro-cases (no perturbation = the logged future; a lateral offset fades out)."""

import json
from pathlib import Path

import pytest
import torch

from marl_edit.cli import main
from marl_edit.config import load_config
from marl_edit.jobs import pretrain_planner_il as J
from marl_edit.planners import imitation as IL
from marl_edit.scenario import Scenario
from marl_edit.sources.synthetic import AgentSpec, make_scenario
from marl_edit.training import imitation

ROOT = Path(__file__).resolve().parents[2]
CI = ROOT / "configs" / "planner_il.ci.yaml"


def run_cli(out: Path, capsys, *extra: str) -> dict:
    argv = ["pretrain", "planner-il", "--config", str(CI), f"output={out}", "--json", *extra]
    assert main(argv) == 0
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def weights(path) -> dict:
    return torch.load(path, weights_only=True)["state_dict"]


def same(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


@pytest.fixture(scope="module")
def first_run(tmp_path_factory):
    """One CI run (module-scoped: the other tests compare against it)."""
    out = tmp_path_factory.mktemp("il1")
    cfg = load_config(CI, J.Config, overrides=[("output", str(out)), ("progress", False)])
    return J.run(cfg), out


def test_ci_run_through_the_cli_is_reproducible(first_run, tmp_path, capsys):
    s1, _ = first_run
    s2 = run_cli(tmp_path / "b", capsys)
    assert Path(s2["weights"]).is_file() and s2["installed"] is None
    assert same(weights(s1["weights"]), weights(s2["weights"]))  # same seed, bit for bit
    h = s2["heldout"]
    assert h["targets"] > 0 and all(torch.isfinite(torch.tensor(h[k])) for k in ("ADE", "FDE"))
    IL.load_weights(s2["weights"])  # loads with weights_only=True
    assert "IL planner" in J.report(s2)


def test_other_seed_gives_other_weights(first_run, tmp_path, capsys):
    s1, _ = first_run
    s2 = run_cli(tmp_path / "c", capsys, "seed=1")
    assert not same(weights(s1["weights"]), weights(s2["weights"]))


def test_resume_is_exact(first_run, tmp_path, capsys):
    s1, _ = first_run
    out = tmp_path / "r"
    run_cli(out, capsys, "epochs=1")
    s2 = run_cli(out, capsys)  # resumes at epoch 1 from the checkpoint
    assert same(weights(s1["weights"]), weights(s2["weights"]))


def test_install_writes_the_asset_path(first_run, tmp_path, capsys, monkeypatch):
    target = tmp_path / "assets" / "planner_il.pt"
    target.parent.mkdir()
    monkeypatch.setattr(IL, "SHIPPED_WEIGHTS", target)
    s1, _ = first_run
    s2 = run_cli(tmp_path / "i", capsys, "--install")
    assert s2["installed"] == str(target)
    assert target.read_bytes() == Path(s2["weights"]).read_bytes()
    assert same(weights(target), weights(s1["weights"]))


# ------------------------------------------------------------------------------ augmentation
def scene() -> Scenario:
    return Scenario.stack(
        [
            make_scenario(
                [AgentSpec(0.0, 4.0, speed=10.0), AgentSpec(30.0, 0.0, speed=8.0)],
                steps=41,
                t_now=10,
            )
        ]
        * 4
    )


def test_no_augmentation_target_is_the_logged_future_in_the_av_frame():
    cfg = J.Config(planner=IL.ILConfig(horizon=20), min_future=5)
    obs, target, valid = imitation.samples(scene(), cfg)
    assert valid.all() and obs["agent_xy"].shape[2] == cfg.planner.history
    expect = torch.arange(1, 21, dtype=target.dtype) * 1.0  # 10 m/s * 0.1 s
    assert torch.allclose(target[..., 0], expect.expand(4, 20), atol=1e-5)
    assert torch.allclose(target[..., 1], torch.zeros(4, 20), atol=1e-5)


def test_perturbation_offsets_fade_back_to_the_log():
    cfg = J.Config(
        planner=IL.ILConfig(horizon=20),
        min_future=5,
        perturb_prob=1.0,
        history_dropout=0.0,
        max_lateral=1.0,
        max_yaw=0.0,
        recover_steps=10,
    )
    gen = torch.Generator().manual_seed(0)
    obs, target, valid = imitation.samples(scene(), cfg, gen)
    gen = torch.Generator().manual_seed(0)
    d = (2 * torch.rand(4, 5, generator=gen, dtype=torch.float64)[:, 2] - 1).float()
    # the AV's pose now moved by d to the right (+y); the target starts near y = 0 in its frame
    # (the offset not yet faded) and ends at -d (back on the log) from step R on
    assert torch.allclose(obs["agent_xy"][:, 0, -1, 1], 4.0 + d, atol=1e-5)
    assert torch.allclose(target[:, -1, 1], -d, atol=1e-5)
    assert (target[:, 0, 1].abs() < 0.05 * d.abs() + 1e-6).all()


def test_history_dropout_hides_the_av_past_only():
    cfg = J.Config(
        planner=IL.ILConfig(horizon=20), min_future=5, history_dropout=1.0, perturb_prob=0.0
    )
    obs, _, _ = imitation.samples(scene(), cfg, torch.Generator().manual_seed(0))
    v = obs["agent_valid"]
    assert not v[:, 0, :-1].any() and v[:, 0, -1].all() and v[:, 1].all()
