"""Which episodes are recorded, and where their files go.

:class:`RecordingPolicy`: OFF (none), EVERY (all), EVERY_K (episodes 0, k, 2k, ...), COLLISIONS
(only episodes whose drive collided). For COLLISIONS the decision comes at the end: record every
episode (``should_record(episode, None)`` is True), then keep the file only if
``should_record(episode, collided)`` (``EpisodeRecorder.close(keep=...)`` deletes its own
``.part`` file otherwise, and nothing else).

File names: ``<scenario-id-sanitised>_ep<NNNN>_<outcome>.rrd`` (:func:`recording_name`), in
``recordings/<job>/<timestamp>/`` by default (:func:`default_folder`; the timestamp is passed in,
never read from a clock here).
"""

from __future__ import annotations

import dataclasses
import enum
import re
from pathlib import Path

from marl_edit.config import ConfigError

OUTCOMES = ("collision", "atfault", "safe", "nodrive")
"""Outcome labels of file names."""


class RecordMode(enum.Enum):
    """Which episodes :class:`RecordingPolicy` records."""

    OFF = "off"
    EVERY = "every"
    EVERY_K = "every-k"
    COLLISIONS = "collisions"


@dataclasses.dataclass(frozen=True)
class RecordingPolicy:
    """Which episodes to record (module docstring)."""

    mode: RecordMode = RecordMode.OFF
    k: int = 1
    """EVERY_K: record episodes whose index is a multiple of k (>= 1)."""

    def __post_init__(self):
        if not isinstance(self.mode, RecordMode):
            raise ConfigError(f"RecordingPolicy.mode must be a RecordMode, got {self.mode!r}")
        if not isinstance(self.k, int) or self.k < 1:
            raise ConfigError(f"RecordingPolicy.k must be an integer >= 1, got {self.k!r}")

    def should_record(self, episode: int, collided: bool | None = None) -> bool:
        """Record (``collided`` None: at the episode's start) / keep (``collided`` known: at its
        end) episode ``episode`` (0-based)?"""
        if self.mode is RecordMode.OFF:
            return False
        if self.mode is RecordMode.EVERY:
            return True
        if self.mode is RecordMode.EVERY_K:
            return episode % self.k == 0
        return True if collided is None else bool(collided)


def sanitise(text: str) -> str:
    """A file-name-safe form of a scenario id: runs of other than [A-Za-z0-9.-] become ``-``."""
    out = re.sub(r"[^A-Za-z0-9.\-]+", "-", text).strip("-.")
    return out or "scenario"


def recording_name(scenario_id: str, episode: int, outcome: str) -> str:
    """``<scenario-id-sanitised>_ep<NNNN>_<outcome>.rrd``; ``outcome`` one of :data:`OUTCOMES`."""
    if outcome not in OUTCOMES:
        raise ConfigError(
            f"recording_name: outcome {outcome!r}; expected one of {', '.join(OUTCOMES)}"
        )
    if episode < 0:
        raise ConfigError(f"recording_name: episode must be >= 0, got {episode}")
    return f"{sanitise(scenario_id)}_ep{episode:04d}_{outcome}.rrd"


def outcome_label(collided: bool | None, at_fault: bool | None = None) -> str:
    """``atfault`` / ``collision`` / ``safe``; ``nodrive`` where no drive ran (None)."""
    if collided is None:
        return "nodrive"
    return "atfault" if at_fault else ("collision" if collided else "safe")


def default_folder(job: str, timestamp: str, root: str | Path = "recordings") -> Path:
    """``<root>/<job>/<timestamp>/`` (``timestamp`` e.g. ``20260101-120000``, passed in)."""
    for name, v in (("job", job), ("timestamp", timestamp)):
        if not v or "/" in v or v in (".", ".."):
            raise ConfigError(f"default_folder: {name} {v!r} is not a folder name")
    return Path(root) / sanitise(job) / timestamp
