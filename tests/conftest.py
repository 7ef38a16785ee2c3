"""Shared test set-up."""

from pathlib import Path

import pytest

from marl_edit.sources.highway import preserve_idm_class_params


@pytest.fixture(autouse=True)
def _isolate_highway_env_class_state():
    """highway-env's MergeEnv rewrites IDMVehicle class attributes on reset; keep each test's
    highway-env traffic independent of which tests ran before it."""
    with preserve_idm_class_params():
        yield


def _stress_suite(
    out: Path, planner: str, *, episodes: int, pool_size: int, num_envs: int, analyze: bool = False
) -> Path:
    """Run ``marl-edit stress --planner PLANNER`` into ``out`` (one torch thread, recordings
    off, its failure analysis only with ``analyze``) and return ``out``; fails where the job
    does not exit 0."""
    import torch

    from marl_edit.cli import main  # the real CLI, as a user runs it

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    argv = ["stress", "--out", str(out), "--quiet", "--json", "--episodes", str(episodes)]
    argv += [f"pool_size={pool_size}", "--num-envs", str(num_envs), "--planner", planner]
    argv += ["recording.mode=off", "--analyze" if analyze else "--no-analyze"]
    try:
        code = main(argv)
    finally:
        torch.set_num_threads(n)
    if code != 0:
        raise AssertionError(f"marl-edit {' '.join(argv)} exited {code}")
    return out


@pytest.fixture(scope="session")
def stress_suite():
    """``stress_suite(out, planner, episodes=, pool_size=, num_envs=, analyze=False)``: a real
    suite made by ``marl-edit stress`` through the CLI (one torch thread, recordings off)."""
    return _stress_suite
