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
    """A job's planner spec (``idm``, ``log``, ``module:Class``, ``file.py:Class``; see
    :func:`marl_edit.planners.load`) must give a planner: the loader builds one now, so an
    unknown name, a missing file or class, or a class without ``act`` is a config error naming
    the spec before any work starts. None passes (a job's "default planner")."""
    if spec is None:
        return
    from marl_edit.planners import PlannerSpecError, load

    if not isinstance(spec, str):
        raise ConfigError(f"{field}: expected a planner spec string, got {spec!r}")
    try:
        load(spec)
    except PlannerSpecError as e:  # its message names the spec: "planner 'x': ..."
        raise ConfigError(str(e) if field == "planner" else f"{field}: {e}") from None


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
