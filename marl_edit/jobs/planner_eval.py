"""``marl-edit planner eval``: a planner in real highway-env and in our simulator, same seeds.

    marl-edit planner eval --planner idm --sim both --env highway-v0 --episodes 20 --seed 0

``--sim highway-env`` drives the planner as highway-env's controlled vehicle
(:func:`marl_edit.planners.highway_env.evaluate`); ``--sim marl-edit`` rolls it out in our
simulator from the same highway-env resets with IDM/MOBIL traffic
(:func:`~marl_edit.planners.highway_env.evaluate_marl_edit`); ``both`` runs the two and prints
them side by side, with the share of seeds on which they agree about a crash. The differences in
set-up between the two are listed in :mod:`marl_edit.planners.highway_env`.
"""

from __future__ import annotations

import dataclasses
import enum

from marl_edit.config import ConfigError
from marl_edit.config.fields import MAX_EPISODES, check_int


class SimChoice(enum.Enum):
    """Which simulator(s) drive the planner."""

    HIGHWAY_ENV = "highway-env"
    MARL_EDIT = "marl-edit"
    BOTH = "both"


NO_LOG = ("log",)
"""Planner specs that follow the AV's logged future: a highway-env episode has none."""


@dataclasses.dataclass(frozen=True)
class Config:
    """Drive a planner in real highway-env and in our simulator on the same seeds."""

    planner: str = "idm"
    """Planner spec (``marl_edit.planners.load``): idm | ppo | il | package.module:ClassName |
    file.py:ClassName."""
    sim: SimChoice = SimChoice.BOTH
    """highway-env | marl-edit | both."""
    env: str = "highway-v0"
    """highway-env gymnasium id (highway-v0, merge-v0, ...), with its default config."""
    episodes: int = 20
    """Episodes per simulator; episode i resets highway-env with seed + i."""
    seed: int = 0
    """Seed of episode 0."""

    def __post_init__(self):
        check_int("episodes", self.episodes, 1, high=MAX_EPISODES)
        check_int("seed", self.seed, 0)
        if not isinstance(self.env, str) or not self.env.strip():
            raise ConfigError(f"env must be a highway-env id such as highway-v0, got {self.env!r}")
        if self.planner in NO_LOG:
            raise ConfigError(
                f"planner {self.planner!r} follows the AV's logged future, and a highway-env "
                "episode has no log; use idm or a plug-in planner"
            )


def run(cfg: Config) -> dict:
    """Run the chosen simulator(s); returns ``{"sims": {name: metrics}, ...}``."""
    import torch

    from marl_edit.evaluation.stats import Rate
    from marl_edit.planners import load
    from marl_edit.planners.highway_env import evaluate, evaluate_marl_edit

    torch.manual_seed(cfg.seed)
    runs = {
        SimChoice.HIGHWAY_ENV: ("highway-env", evaluate),
        SimChoice.MARL_EDIT: ("marl-edit", evaluate_marl_edit),
    }
    chosen = list(runs) if cfg.sim is SimChoice.BOTH else [cfg.sim]
    sims = {}
    for choice in chosen:
        name, fn = runs[choice]
        out = fn(load(cfg.planner), cfg.env, cfg.episodes, cfg.seed)  # a fresh planner each
        out["collision_ci95"] = Rate(out["collisions"], out["episodes"]).ci95_rounded(4)
        sims[name] = out
    summary = {
        "planner": cfg.planner,
        "env": cfg.env,
        "episodes": cfg.episodes,
        "seed": cfg.seed,
        "sims": sims,
    }
    if len(sims) == 2:
        a, b = (sims[n]["episode_crashed"] for n in ("highway-env", "marl-edit"))
        summary["crash_agreement"] = sum(x == y for x, y in zip(a, b, strict=True)) / len(a)
    return summary


def report(s: dict) -> str:
    """A small table: one row per simulator (``clipped``: the steps whose continuous action was
    clipped, to ``ContinuousAction``'s ranges in highway-env, to the vehicle bounds in ours)."""
    head = (
        f"{'sim':<12} {'collision rate':>14} {'95% CI':>15} {'mean speed':>11} {'episodes':>9} "
        f"{'steps':>7} {'clipped':>8} {'wall s':>8}"
    )
    lines = [
        f"planner {s['planner']} on {s['env']}, seeds {s['seed']}..{s['seed'] + s['episodes'] - 1}",
        head,
    ]
    for name, m in s["sims"].items():
        lo, hi = m["collision_ci95"]
        lines.append(
            f"{name:<12} {m['collision_rate']:>14.3f} {f'[{lo:.3f}, {hi:.3f}]':>15} "
            f"{m['mean_speed']:>9.2f} m/s {m['episodes']:>7} {m['steps']:>7} "
            f"{m['clipped_actions']:>8} {m['wall_s']:>8.1f}"
        )
    if "crash_agreement" in s:
        lines.append(f"same crash outcome on {s['crash_agreement']:.0%} of the seeds")
    return "\n".join(lines)
