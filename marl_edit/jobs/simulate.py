"""``marl-edit simulate``: roll a planner out on recorded highway-env traffic.

Records ``n`` scenarios of highway-env's own IDM/MOBIL traffic on ``world`` (cached under
``$MARL_EDIT_CACHE/scenarios``), drives the AV closed-loop with the planner and reports the
collision and off-road rates.
"""

from __future__ import annotations

import dataclasses
import sys
import time

from marl_edit.config import ConfigError
from marl_edit.config.fields import MAX_POOL, check_device_name, check_int
from marl_edit.jobs import checks
from marl_edit.jobs.choices import World, check_planner
from marl_edit.sim.traffic import TrafficMode
from marl_edit.sources.highway import TrafficConfig


@dataclasses.dataclass(frozen=True)
class Config:
    """Roll the IDM planner out on generated highway-env scenarios."""

    world: World = World.HIGHWAY
    """highway-env road world."""
    n: int = 64
    """Scenarios to record and drive."""
    seed: int = 0
    """Seed of the recorded traffic (scenario i uses child seed i of it)."""
    horizon: int | None = None
    """Steps to drive (0.1 s each); None = to the end of the logged window."""
    planner: str = "idm"
    """AV planner: idm | log | package.module:Class | path/to/file.py:Class
    (:func:`marl_edit.planners.load`)."""
    traffic_mode: TrafficMode = TrafficMode.REPLAY
    """How the other agents move: replay their logs, IDM/MOBIL drivers, or replay-idm (their
    logged path and schedule, braking by IDM for a leader, the AV included)."""
    reactive: bool = False
    """Shorthand for traffic_mode = idm (other agents drive with IDM/MOBIL)."""
    device: str = "cpu"
    """torch device of the rollout: cpu, cuda, cuda:N or mps."""
    workers: int = 2
    """Processes recording highway-env traffic."""
    cache: bool = True
    """Reuse recorded scenarios from $MARL_EDIT_CACHE/scenarios when the same request was made before."""
    quiet: bool = False
    """No progress bar on stderr."""
    traffic: TrafficConfig = TrafficConfig()
    """The recorded traffic."""

    def __post_init__(self):
        if self.reactive:
            if self.traffic_mode not in (TrafficMode.REPLAY, TrafficMode.IDM):
                raise ConfigError(
                    "reactive: true is traffic_mode = idm; it contradicts traffic_mode = "
                    f"{self.traffic_mode.value}"
                )
            object.__setattr__(self, "traffic_mode", TrafficMode.IDM)
        check_int("n", self.n, 1, high=MAX_POOL)
        check_planner("planner", self.planner)
        check_int("seed", self.seed, 0)
        check_int("workers", self.workers, 1)
        check_device_name("device", self.device)
        if self.horizon is not None and not 1 <= self.horizon <= self.traffic.future_steps:
            raise ConfigError(
                f"horizon must be in [1, traffic.future_steps={self.traffic.future_steps}], "
                f"got {self.horizon}"
            )


def run(cfg: Config) -> dict:
    """Record, roll out, and return the summary (rates, counts, seconds)."""
    import torch
    from tqdm import tqdm

    from marl_edit.metrics.collision_rate import collision_rate
    from marl_edit.planners import load
    from marl_edit.sim.rollout import rollout
    from marl_edit.sources.highway import default_cache_dir, generate

    checks.require_device(cfg.device)
    planner = load(cfg.planner, cfg.device)
    torch.manual_seed(cfg.seed)
    t0 = time.perf_counter()
    with tqdm(
        total=cfg.n,
        desc=f"recording {cfg.world.value} traffic",
        unit="scn",
        file=sys.stderr,
        disable=cfg.quiet,
    ) as bar:
        scenarios = generate(
            cfg.world.value,
            cfg.n,
            cfg.seed,
            config=cfg.traffic,
            device=cfg.device,
            workers=cfg.workers,
            cache_dir=default_cache_dir() / "scenarios" if cfg.cache else None,
            progress=lambda done, total: bar.update(done - bar.n),
        )
    t1 = time.perf_counter()
    result = rollout(scenarios, planner, cfg.horizon, traffic=cfg.traffic_mode)
    t2 = time.perf_counter()
    valid = ~result.invalid  # a failed (plug-in) planner's drive is no collision nor off-road

    def rate(flags):  # (rate, count) over the valid drives; (0, 0) when none is valid
        if not bool(valid.any()):
            return torch.tensor(0.0), torch.tensor(0)
        return collision_rate(flags, valid)

    coll_rate, coll_count = rate(result.collided)
    fault_rate, fault_count = rate(result.collided_at_fault)
    off_rate, off_count = rate(result.went_offroad)
    return {
        "world": cfg.world.value,
        "scenarios": cfg.n,
        "seed": cfg.seed,
        "planner": cfg.planner,
        "traffic": cfg.traffic_mode.value,
        "horizon_steps": int(result.ego_action.shape[1]),
        "collision_rate": round(float(coll_rate), 4),
        "collisions": int(coll_count),
        "at_fault_collision_rate": round(float(fault_rate), 4),
        "at_fault_collisions": int(fault_count),
        "offroad_rate": round(float(off_rate), 4),
        "offroad": int(off_count),
        "invalid": int(result.invalid.sum()),
        "record_s": round(t1 - t0, 2),
        "rollout_s": round(t2 - t1, 3),
    }


def report(s: dict) -> str:
    """The summary as the lines ``marl-edit simulate`` prints."""
    n = s["scenarios"]
    return "\n".join(
        [
            f"{s['world']}: {n} scenarios, seed {s['seed']}, planner {s['planner']}"
            f", {s['traffic']} traffic, {s['horizon_steps']} steps",
            f"  collision rate {s['collision_rate']:.3f} ({s['collisions']}/{n}), at fault "
            f"{s['at_fault_collision_rate']:.3f} ({s['at_fault_collisions']}/{n})",
            f"  off-road rate  {s['offroad_rate']:.3f} ({s['offroad']}/{n})",
            *(
                [f"  invalid drives {s['invalid']}/{n} (the planner failed; not in the rates)"]
                if s.get("invalid")
                else []
            ),
            f"  recorded in {s['record_s']} s, rolled out in {s['rollout_s']} s",
        ]
    )
