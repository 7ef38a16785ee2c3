"""EditorVecEnv hands its recordings the scenes its episodes went through: the same tensors a
replay of the edit log gives."""

import pytest

import marl_edit.env as env_pkg
from marl_edit.edits.log import replay_steps
from marl_edit.record import episode as E
from marl_edit.record.policy import RecordingPolicy, RecordMode


def test_every_public_name_of_the_env_package_resolves():
    for name in env_pkg.__all__:
        assert getattr(env_pkg, name) is not None
    with pytest.raises(AttributeError):
        env_pkg.no_such_name  # noqa: B018


@pytest.mark.parametrize("editor", ["default", "random"])
def test_kept_scenes_equal_the_replay(monkeypatch, tmp_path, editor):
    from marl_edit.evaluation.stress import stress_test

    seen = []
    orig = E.EpisodeWriter.finished

    def finished(self, episode, base, log, *, scenes=None, **kw):
        assert scenes is not None  # recorded from the env's own scenes, never replayed
        ref = replay_steps(base, log, self.edit_config, model=self.model)
        assert len(ref) == len(scenes)
        assert all(E._same(a, b) for a, b in zip(ref, scenes, strict=True))
        seen.append(episode)
        return orig(self, episode, base, log, scenes=scenes, **kw)

    monkeypatch.setattr(E.EpisodeWriter, "finished", finished)
    r = stress_test(
        "idm",
        editor=editor,
        episodes=4,
        num_envs=4,
        seed=1,
        pool_size=8,
        record=RecordingPolicy(mode=RecordMode.EVERY),
    )
    assert sorted(seen) == list(range(r.episodes))


def test_core_driven_directly_falls_back_to_the_replay():
    """A core reset behind the view's back: the view no longer knows the episodes' scenes."""
    from marl_edit.env.vec_env import _SceneHistory
    from marl_edit.search.editors import editor_env

    env, _, _, _ = editor_env(
        "default", scenarios=None, num_envs=2, seed=0, device="cpu", planner="idm", pool_size=4
    )
    core = env.core
    h = _SceneHistory(core)
    core.reset(seed=3)  # not through the view
    h.before_step()
    assert h.of_row(0, core.scenario.index([0])) is None
    h.restart()
    h.before_step()
    assert len(h.of_row(0, core.scenario.index([0]))) == 2
