"""Closed choices shared by several jobs."""

from __future__ import annotations

import dataclasses
import enum

from marl_edit.config import ConfigError
from marl_edit.record.policy import RecordingPolicy, RecordMode


class World(enum.Enum):
    """highway-env road worlds."""

    HIGHWAY = "highway"
    MERGE = "merge"
    INTERSECTION = "intersection"


class DataSource(enum.Enum):
    """Where recordings (``data build``) or training samples (``pretrain``) come from."""

    COMMONROAD = "commonroad"
    """CommonRoad XML files: the NGSIM data (``$MARL_EDIT_DATA/train`` by default). Also accepted as ``ngsim``."""
    ARGOVERSE2 = "argoverse2"
    """Argoverse 2 motion-forecasting files (``data build`` only)."""
    HIGHWAY = "highway"
    """The embedded default: highway-env IDM/MOBIL traffic (no data download)."""
    FILE = "file"
    """A saved scenario file (``pretrain plausibility`` only)."""

    @classmethod
    def _missing_(cls, value):
        return cls.COMMONROAD if value == "ngsim" else None


def check_planner(field: str, spec: str | None) -> None:
    """:func:`marl_edit.planners.loader.check_planner` (imported when a config is checked, so
    that a job's ``--help`` loads no planner)."""
    from marl_edit.planners.loader import check_planner as check

    check(field, spec)


@dataclasses.dataclass(frozen=True)
class RecordConfig:
    """Which episodes a job writes as Rerun ``.rrd`` recordings, and where."""

    mode: RecordMode = RecordMode.OFF
    """off | every | every-k | collisions (only episodes whose drive collided)."""
    k: int = 1
    """every-k: record episodes 0, k, 2k, ..."""
    dir: str | None = None
    """Output folder; None = ``recordings/<job>/<timestamp>/``."""

    def __post_init__(self):
        if not isinstance(self.k, int) or isinstance(self.k, bool) or self.k < 1:
            raise ConfigError(f"record.k must be an integer >= 1, got {self.k!r}")
        if self.dir is not None and not str(self.dir).strip():
            raise ConfigError("record.dir must be a folder path or null, got an empty string")

    @property
    def policy(self) -> RecordingPolicy:
        return RecordingPolicy(self.mode, self.k)
