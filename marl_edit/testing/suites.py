"""Real stress suites for tests: ``marl-edit stress`` through the CLI, small and recorded off."""

from __future__ import annotations

from pathlib import Path


def stress_suite(
    out: Path, planner: str, *, episodes: int, pool_size: int, num_envs: int, analyze: bool = False
) -> Path:
    """Run ``marl-edit stress --planner PLANNER`` into ``out`` (one torch thread, recordings
    off, its failure analysis only with ``analyze``) and return ``out``; fails where the job
    does not exit 0."""
    import torch

    from marl_edit.cli import main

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
