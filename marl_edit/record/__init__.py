"""Episode recordings in Rerun's ``.rrd`` format: writing (:mod:`.recorder`), reading back
(:mod:`.reader`), a matplotlib bird's-eye PNG (:mod:`.png`), and which episodes to keep and how
their files are named (:mod:`.policy`)."""

from marl_edit.record.policy import (
    RecordingPolicy,
    RecordMode,
    default_folder,
    outcome_label,
    recording_name,
)
from marl_edit.record.reader import Outcome, Recording, read_recording, read_rows
from marl_edit.record.recorder import EpisodeRecorder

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
