"""Recordings from the environments: the policy decides per finished episode, recording never
changes a result, the files read back to the episode they came from, Ctrl-C leaves no half file."""

import json

import numpy as np
import pytest
import torch

from marl_edit.cli import main
from marl_edit.edits.action import NUM_PARAMS
from marl_edit.edits.base import Op
from marl_edit.env import EditorVecEnv, EnvConfig, PlannerPolicy, aec_env, load_pool
from marl_edit.env.aec import EDITOR, PLANNER
from marl_edit.errors import InputError
from marl_edit.planners import IDMPlanner
from marl_edit.record import RecordingPolicy, RecordMode, read_recording
from marl_edit.record import episode as episode_module
from marl_edit.sim.planner import ActionKind

B = 6


def config(**kw) -> EnvConfig:
    return EnvConfig(pool="highway", pool_size=8, max_edits=3, **kw)


@pytest.fixture(scope="module")
def pool():
    return load_pool(config())


def undrivable_heavy(obs, g: torch.Generator) -> torch.Tensor:
    """Valid edits, Undrivable on half the rows (the edit that makes the IDM planner collide)."""
    meta = torch.multinomial(obs["meta_mask"].float(), 1, generator=g)[:, 0]
    und = (torch.rand(meta.shape, generator=g) < 0.5) & obs["meta_mask"][:, int(Op.UNDRIVABLE)]
    meta = torch.where(und, int(Op.UNDRIVABLE), meta)
    agents = obs["agent_mask"].float()
    agents = torch.where(agents.sum(-1, keepdim=True) > 0, agents, 1.0)
    agent = torch.multinomial(agents, 1, generator=g)[:, 0]
    params = torch.rand(meta.shape[0], NUM_PARAMS, generator=g) * 2 - 1
    params[und, 0] = torch.rand(int(und.sum()), generator=g) * 0.3  # a little ahead of the AV
    params[und, 1] = 0.0  # on the AV's lane centre
    return torch.cat([meta[:, None].float(), agent[:, None].float(), params], 1)


class KeepsSpeed:
    """Drives straight on at its speed: it hits what stands in its lane (IDM now pulls out
    around a parked car, as highway-env's IDMVehicle does, and the gates keep boxes out of its
    stopping distance, so the IDM planner seldom collides in a few episodes)."""

    action_kind = ActionKind.CONTINUOUS

    def reset(self, scenario, geometry, mask=None):
        pass

    def act(self, obs):
        return torch.zeros(obs.ego.shape[0], 2, dtype=obs.ego.dtype)


def run(pool, steps, **kw):
    env = EditorVecEnv(config(num_envs=B, seed=2), KeepsSpeed(), pool=pool, **kw)
    g = torch.Generator().manual_seed(1)
    obs = env.reset(seed=2)
    out = []
    for _ in range(steps):
        obs, reward, dones, _ = env.step(undrivable_heavy(obs, g))
        out.append((reward.clone(), dones.clone(), env.last_result))
    return env, out


def test_collisions_policy_keeps_only_collided_episodes_and_changes_no_result(pool, tmp_path):
    plain, ref = run(pool, 8)
    env, got = run(pool, 8, record=RecordingPolicy(RecordMode.COLLISIONS), record_dir=tmp_path)
    for (r0, d0, s0), (r1, d1, s1) in zip(ref, got, strict=True):
        assert torch.equal(r0, r1) and torch.equal(d0, d1)
        assert torch.equal(s0.finished, s1.finished)
        assert {b: log.to_json() for b, log in s0.finished_logs.items()} == {
            b: log.to_json() for b, log in s1.finished_logs.items()
        }
        if s0.final_scenario is not None:
            assert torch.equal(s0.final_scenario.agent_xy, s1.final_scenario.agent_xy)
    collided = [bool(c) for _, _, s in got for c in s.collided[s.finished]]
    assert any(collided) and not all(collided), collided
    files = sorted(tmp_path.glob("*.rrd"))
    assert len(files) == sum(collided) == len(env.recorder.written)
    assert not list(tmp_path.glob("*.part"))
    # each file is the episode it names: outcome, edits and the final rewards read back
    finished = [(s, k, int(b)) for _, _, s in got for k, b in enumerate(s.finished)]
    by_episode = {i: f for i, f in enumerate(finished)}
    for f in files:
        rec = read_recording(f)
        s, k, b = by_episode[rec.episode]
        assert rec.outcome.collided and rec.outcome.at_fault == bool(s.collided_at_fault[b])
        log = s.finished_logs[b]
        assert len(rec.edits) == len(log.records) and rec.scenario_id == log.base_id
        assert rec.meta["source"] == "highway" and rec.meta["planner"] == "KeepsSpeed"
        assert rec.meta["seed"] == str(int(s.seed[b]) >> 8)
        assert rec.rewards["risk"][-1] == pytest.approx(float(s.terms["risk"][b]))


def test_every_k_and_off(pool, tmp_path):
    env, got = run(pool, 5, record=RecordingPolicy(RecordMode.EVERY_K, 3), record_dir=tmp_path)
    n = env.episodes_finished
    assert n >= 4
    assert sorted(read_recording(f).episode for f in tmp_path.glob("*.rrd")) == list(range(0, n, 3))
    off, _ = run(pool, 1)
    assert off.recorder is None
    with pytest.raises(InputError, match="keep_logs"):
        EditorVecEnv(
            config(num_envs=B, keep_logs=False),
            IDMPlanner(),
            pool=pool,
            record=RecordingPolicy(RecordMode.EVERY),
            record_dir=tmp_path,
        )


def test_aec_records_its_own_drive(pool, tmp_path):
    env = aec_env(config(), IDMPlanner(), pool=pool)
    rec_env = aec_env(
        config(),
        IDMPlanner(),
        pool=pool,
        record=RecordingPolicy(RecordMode.EVERY),
        record_dir=tmp_path,
    )
    results = []
    for e in (env, rec_env):
        e.reset(seed=5)
        e.action_space(EDITOR).seed(5)
        policy = PlannerPolicy(IDMPlanner(), e)
        while e.phase != "done":
            if e.agent_selection == PLANNER:
                e.step(policy(None))
            else:
                e.step(e.action_space(EDITOR).sample(e.infos[EDITOR]["action_mask"]))
        results.append((e.infos[EDITOR]["terms"], e.infos[EDITOR]["drive_steps"]))
    assert results[0] == results[1]  # recording changes nothing
    rec = read_recording(rec_env.last_recording)
    assert rec.episode == 0 and len(rec.edits) == len(rec_env.edit_log.records)
    assert len(rec.driven) == results[1][1] + 1  # the AV's path: start + one point per drive step
    drove = rec_env.drive_rollout().ego[0, :, :2].numpy()
    assert np.allclose(rec.driven, drove, atol=1e-4)


def test_an_interrupted_write_leaves_no_file_and_keeps_the_earlier_ones(
    pool, tmp_path, monkeypatch
):
    env, _ = run(pool, 3, record=RecordingPolicy(RecordMode.EVERY), record_dir=tmp_path)
    before = sorted(tmp_path.iterdir())
    assert before and all(p.suffix == ".rrd" for p in before)
    real = episode_module.EpisodeRecorder.drive

    def interrupted(self, *a, **k):
        real(self, *a, **k)
        raise KeyboardInterrupt

    monkeypatch.setattr(episode_module.EpisodeRecorder, "drive", interrupted)
    g = torch.Generator().manual_seed(9)
    with pytest.raises(KeyboardInterrupt):
        for _ in range(6):
            env.step(undrivable_heavy(env.get_observations(), g))
    assert sorted(tmp_path.iterdir()) == before  # nothing half-written, nothing lost
    for f in before:
        assert read_recording(f).edits


def test_play_record_writes_one_readable_file_per_episode_and_the_same_summary(tmp_path, capsys):
    args = ["play", "--episodes", "3", "--seed", "1", "--quiet", "--json", "env.pool_size=8"]
    assert main(args) == 0
    plain = json.loads(capsys.readouterr().out)
    assert main([*args, "--record", str(tmp_path / "rec")]) == 0
    rec = json.loads(capsys.readouterr().out)
    files = rec.pop("recordings")
    assert rec.pop("recordings_dir") == str(tmp_path / "rec")
    assert plain.pop("recordings") == [] and plain.pop("recordings_dir") is None
    for ep in rec["per_episode"]:
        ep.pop("recording")
    assert rec == plain
    assert len(files) == 3 and sorted(files) == sorted(
        str(p) for p in (tmp_path / "rec").glob("*.rrd")
    )
    for i, ep in enumerate(plain["per_episode"]):
        r = read_recording(next(f for f in files if f"_ep{i:04d}_" in f))
        assert r.scenario_id == ep["base"] and len(r.edits) == len(ep["edits"])
        assert r.outcome.collided == ep["collided"]


def test_planner_vec_env_records_collided_drives_as_episodes_without_edits(pool, tmp_path):
    from marl_edit.env import PlannerVecEnv
    from marl_edit.env.planner_vec_env import PlannerEnvConfig

    cfg = PlannerEnvConfig(config(num_envs=4))
    env = PlannerVecEnv(
        cfg, pool=pool, record=RecordingPolicy(RecordMode.COLLISIONS), record_dir=tmp_path
    )
    plain = PlannerVecEnv(cfg, pool=pool)
    flat_out = torch.tensor([[5.0, 0.0]] * 4)  # full throttle, straight: rear-ends a leader
    collided = 0
    for _ in range(100):
        _, r1, d1, extras = env.step(flat_out)
        _, r0, d0, _ = plain.step(flat_out)
        assert torch.equal(r0, r1) and torch.equal(d0, d1)  # recording changes nothing
        if d1.any():
            collided += round(float(extras["log"]["episode/collision"]) * int(d1.sum()))
    files = sorted(tmp_path.glob("*.rrd"))
    assert env.episodes_finished >= 6 and 1 <= collided < env.episodes_finished
    assert len(files) == collided
    for f in files:
        rec = read_recording(f)
        assert rec.outcome.collided and rec.edits == ()
        assert len(rec.driven) >= 2 and rec.meta["job"] == "planner-vec-env"
    cfg = PlannerEnvConfig(config(num_envs=4), horizon=20)
    # EVERY: one file per finished drive, the driven path as long as the drive
    every = PlannerVecEnv(
        cfg, pool=pool, record=RecordingPolicy(RecordMode.EVERY), record_dir=tmp_path / "all"
    )
    for _ in range(21):
        every.step(torch.zeros(4, 2))
    recs = [read_recording(f) for f in sorted((tmp_path / "all").glob("*.rrd"))]
    assert len(recs) == every.episodes_finished >= 4
    assert all(len(r.driven) == 21 for r in recs if not r.outcome.collided)  # start + 20 steps


def test_ctrl_c_during_a_recorded_play_leaves_every_finished_file_readable(tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "rec"
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "PYTHONFAULTHANDLER": "1"}
    cmd = [sys.executable, "-m", "marl_edit.cli", "play", "--episodes", "500", "--quiet"]
    proc = subprocess.Popen(
        [*cmd, "--record", str(out), "env.pool_size=8"],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        # Ctrl-C at a terminal: a child of a background job (CI under nohup or '&') inherits
        # SIGINT ignored, and then Python raises no KeyboardInterrupt at all
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    try:
        deadline = time.monotonic() + 240
        while len(list(out.glob("*.rrd"))) < 3 and time.monotonic() < deadline:
            assert proc.poll() is None, proc.communicate()
            time.sleep(0.2)
        assert len(list(out.glob("*.rrd"))) >= 3, "no recordings appeared"
        proc.send_signal(signal.SIGINT)
        try:
            _, err = proc.communicate(timeout=120)
        except subprocess.TimeoutExpired:
            # not an exit: say where the child is stuck (faulthandler dumps every thread on
            # SIGABRT), or that it exited and something else holds its pipes open
            alive = proc.poll() is None
            if alive:
                proc.send_signal(signal.SIGABRT)
            _, err = proc.communicate(timeout=30)
            pytest.fail(f"no exit 120 s after SIGINT (alive: {alive}); stderr:\n{err[-6000:]}")
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert "interrupted" in err and "Traceback" not in err
    files = sorted(out.glob("*.rrd"))
    assert not list(out.glob("*.part"))  # the file being written was removed, not left half
    for f in files:
        rec = read_recording(f)  # every finished episode's file is whole
        assert rec.outcome is not None and rec.edits


def test_play_refuses_a_folder_that_holds_recordings_and_changes_nothing(tmp_path, capsys):
    out = tmp_path / "rec"
    args = ["play", "--episodes", "1", "--quiet", "--record", str(out), "env.pool_size=8"]
    assert main(args) == 0
    (f,) = out.glob("*.rrd")
    before = f.read_bytes()
    capsys.readouterr()
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "holds recordings already" in err[0]
    assert list(out.glob("*.rrd")) == [f] and f.read_bytes() == before
