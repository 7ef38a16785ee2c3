"""``marl_edit.evaluation.stress_test``: the Python API runs the README's snippet, agrees with
the ``marl-edit stress`` job on the same seed, and refuses what it cannot run."""

import re
from pathlib import Path

import pytest
import torch

from marl_edit.config import ConfigError
from marl_edit.evaluation import DriveRates, Rate, StressResult, stress_test

README = Path(__file__).resolve().parents[2] / "README.md"


def _snippet() -> str:
    text = README.read_text()
    section = text.split("\n## Python API\n", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```python\n(.*?)```", section, flags=re.S)
    assert len(blocks) == 1, "the Python API section holds one python block"
    return blocks[0]


def test_readme_snippet_runs_and_finds_the_cruising_planners_failures(capsys):
    scope: dict = {}
    exec(compile(_snippet(), str(README), "exec"), scope)  # noqa: S102 - our own README
    result = scope["result"]
    assert isinstance(result, StressResult)
    assert isinstance(result.stressed, DriveRates) and isinstance(result.base, DriveRates)
    assert result.episodes == 32 and result.base.drives == 64
    assert result.planner.endswith(":Cruise")
    # the counts agree with the rows
    rows = result.episode_rows
    assert result.stressed.at_fault == Rate(sum(r["at_fault"] for r in rows), 32)
    assert len(result.failing) == result.stressed.collision.k
    # a planner that never brakes is hit or hits: the editor makes it fail more than the bases
    assert result.stressed.collision.value > result.base.collision.value
    printed = capsys.readouterr().out
    assert f"at fault: {result.stressed.at_fault}" in printed
    assert printed.count("\n") == 1 + min(3, len(result.failing))


def test_api_equals_the_job_on_the_same_seed(tmp_path):
    from marl_edit.jobs import stress
    from marl_edit.record.policy import RecordMode

    # 8 bases, not the editor's 64: the base drives are run once per base by both sides; the
    # agreement checked does not depend on how many there are
    job = stress.run(
        stress.Config(
            episodes=8,
            num_envs=4,
            seed=3,
            pool_size=8,
            out=str(tmp_path / "s"),
            quiet=True,
            recording=stress.RecordConfig(mode=RecordMode.OFF),
        )
    )
    assert job["pool_size"] == 8
    api = stress_test("idm", episodes=8, num_envs=4, seed=3, pool_size=8).to_json()
    for key in ("stressed", "base", "failures", "realism", "operations", "planner_rollouts"):
        assert api[key] == job[key], key
    strip = ("suite", "recording")
    assert [{k: v for k, v in r.items() if k not in strip} for r in api["episode_rows"]] == [
        {k: v for k, v in r.items() if k not in strip} for r in job["episode_rows"]
    ]


def test_a_planner_object_runs_in_this_process_only():
    class Still:
        def act(self, obs):
            return torch.zeros(obs.ego.shape[0], 2)

    with pytest.raises(ConfigError, match="planner object runs in this process only"):
        stress_test(Still(), episodes=2, workers=2)


def test_rate_is_k_of_n_with_its_wilson_interval():
    r = Rate(3, 10)
    assert r.value == 0.3
    lo, hi = r.ci95
    assert lo == pytest.approx(0.1078, abs=1e-4) and hi == pytest.approx(0.6032, abs=1e-4)
    assert str(r) == "0.300 (0.108-0.603)"
    assert Rate(0, 0).value is None and Rate(0, 0).ci95 is None and str(Rate(0, 0)) == "n/a"
    assert Rate(0, 0).to_json() == {"k": 0, "n": 0, "rate": None, "ci95": None}
    with pytest.raises(ValueError, match="0 <= k <= n"):
        Rate(4, 3)
    with pytest.raises(TypeError, match="must be an int"):
        Rate(1.5, 3)
