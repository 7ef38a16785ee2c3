"""Recordings of the editing environments' episodes: one :class:`~marl_edit.record.episode.
EpisodeWriter` per env, set up from its core (metadata, edit config, plausibility model, the
pool's anchors), and the default folder ``recordings/<job>/<timestamp>/``."""

from __future__ import annotations

import time
from pathlib import Path

import torch

from marl_edit.errors import InputError
from marl_edit.record.episode import EpisodeWriter, config_hash
from marl_edit.record.policy import RecordingPolicy, RecordMode, default_folder


def timestamp() -> str:
    """The local time as ``YYYYmmdd-HHMMSS`` (a folder name of :func:`default_folder`)."""
    return time.strftime("%Y%m%d-%H%M%S")


def episode_writer(
    core,
    policy: RecordingPolicy,
    folder: str | Path | None,
    *,
    job: str,
    planner: str | None = None,
) -> EpisodeWriter | None:
    """The writer of ``core``'s episodes (an :class:`~marl_edit.env.core.EditorCore`), or None
    when ``policy`` is OFF. ``folder`` None: ``recordings/<job>/<timestamp>/``. The core must
    keep edit logs (``EnvConfig.keep_logs``): a recording is replayed from its log."""
    if not isinstance(policy, RecordingPolicy):
        raise InputError(f"{job}: the recording policy must be a RecordingPolicy, got {policy!r}")
    if policy.mode is RecordMode.OFF:
        return None
    if not core.cfg.keep_logs:
        raise InputError(
            f"{job}: recording needs EnvConfig.keep_logs = true (episodes replay from their logs)"
        )
    out = Path(folder) if folder is not None else default_folder(job, timestamp())
    anchors = core.pool.anchors

    def risk(scenarios, base_index: int):
        index = torch.full((scenarios.batch_size,), base_index, device=core.device)
        return core.risk(scenarios, anchors.index(index))

    meta = {
        "source": str(core.pool.spec),
        "config_hash": config_hash(core.cfg),
        "planner": planner or type(core.planner).__name__,
        "job": job,
        "traffic": core.traffic.value,
    }
    return EpisodeWriter(
        policy, out, meta=meta, edit_config=core.cfg.edits, model=core.model, risk=risk
    )
