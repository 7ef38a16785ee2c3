"""One frozen config dataclass per job, nesting the subsystem configs."""

from __future__ import annotations

import dataclasses
import enum

from marl_edit.sources.dataset import WindowConfig
from marl_edit.sources.highway import TrafficConfig


class World(enum.Enum):
    """highway-env road worlds."""

    HIGHWAY = "highway"
    MERGE = "merge"
    INTERSECTION = "intersection"


class PlannerKind(enum.Enum):
    """Built-in AV planners."""

    IDM = "idm"


@dataclasses.dataclass(frozen=True)
class SimulateConfig:
    """``marl-edit simulate``: roll a planner out on generated highway-env scenarios."""

    world: World = World.HIGHWAY
    n: int = 64
    """Scenarios."""
    seed: int = 0
    horizon: int | None = None
    """Steps to drive (0.1 s each); None = to the end of the logged window."""
    planner: PlannerKind = PlannerKind.IDM
    reactive: bool = False
    """Other agents drive with IDM/MOBIL instead of replaying their logs."""
    device: str = "cpu"
    workers: int = 2
    """Processes recording highway-env traffic."""
    cache: bool = True
    """Reuse generated scenarios from the cache folder when the same request was made before."""
    traffic: TrafficConfig = TrafficConfig()

    def __post_init__(self):
        if self.n < 1:
            raise ValueError(f"n must be >= 1, got {self.n}")
        if self.horizon is not None and not 1 <= self.horizon <= self.traffic.future_steps:
            raise ValueError(
                f"horizon must be in [1, traffic.future_steps={self.traffic.future_steps}], "
                f"got {self.horizon}"
            )
        if self.workers < 1:
            raise ValueError(f"workers must be >= 1, got {self.workers}")


class DataSource(enum.Enum):
    """Where dataset windows come from."""

    COMMONROAD = "commonroad"
    ARGOVERSE2 = "argoverse2"
    HIGHWAY = "highway"
    """The embedded default: highway-env IDM/MOBIL traffic (no data download)."""


@dataclasses.dataclass(frozen=True)
class DataBuildConfig:
    """``marl-edit data build``: cut recordings into cached window datasets."""

    source: DataSource = DataSource.COMMONROAD
    paths: tuple[str, ...] = ()
    """Files or folders; empty = ``$MARL_EDIT_DATA/train`` for CommonRoad."""
    split: str | None = None
    """``train`` or ``heldout``; None = held-out iff a path has a ``heldout`` component."""
    out: str | None = None
    """Dataset folder; None = ``$MARL_EDIT_CACHE/datasets/<name>``."""
    world: World = World.HIGHWAY
    n: int = 64
    seed: int = 0
    workers: int = 2
    window: WindowConfig = WindowConfig()

    def __post_init__(self):
        if self.split not in (None, "train", "heldout"):
            raise ValueError(f"split must be 'train' or 'heldout', got {self.split!r}")
        if self.n < 1:
            raise ValueError(f"n must be >= 1, got {self.n}")
