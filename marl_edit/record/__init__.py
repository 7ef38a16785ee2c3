"""Episode recordings in Rerun's ``.rrd`` format: writing (:mod:`.recorder`), reading back
(:mod:`.reader`), a matplotlib bird's-eye PNG (:mod:`.png`), and which episodes to keep and how
their files are named (:mod:`.policy`).

The policy's names are imported here; the reader's and the recorder's on first use (the recorder
pulls in torch and the edit stack), so that a job config naming a :class:`RecordMode` (and with
it ``marl-edit JOB --help``) does not pay for them.
"""

from __future__ import annotations

import typing

from marl_edit.record.policy import (
    RecordingPolicy,
    RecordMode,
    default_folder,
    outcome_label,
    recording_name,
)

if typing.TYPE_CHECKING:
    from marl_edit.record.reader import Outcome, Recording, read_recording, read_rows
    from marl_edit.record.recorder import EpisodeRecorder

_READER = ("Outcome", "Recording", "read_recording", "read_rows")
"""The names :mod:`.reader` gives, imported by :func:`__getattr__`."""

__all__ = [
    "EpisodeRecorder",
    "Outcome",
    "RecordMode",
    "Recording",
    "RecordingPolicy",
    "default_folder",
    "outcome_label",
    "read_recording",
    "read_rows",
    "recording_name",
]


def __getattr__(name: str):
    """The reader's and the recorder's names, imported on first use (PEP 562)."""
    if name in _READER:
        from marl_edit.record import reader

        return getattr(reader, name)
    if name == "EpisodeRecorder":
        from marl_edit.record.recorder import EpisodeRecorder

        return EpisodeRecorder
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
