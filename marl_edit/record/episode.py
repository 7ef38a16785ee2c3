"""Recording finished episodes: what the environments and jobs call when an episode ends.

An episode is recorded from what makes it replayable, not from a copy of its intermediate
states: its base scenario and edit log (replayed step by step with
:func:`marl_edit.edits.log.replay_steps`, bit for bit the scenes the editor saw), the final
scenario the episode produced (checked against the replay) and the planner's drive of it (a
:class:`~marl_edit.sim.rollout.Rollout`, B = 1). Nothing is kept while the episode runs, so
recording costs nothing for the episodes the policy drops and never changes a result: it reads
copies and writes only its own files.

    writer = EpisodeWriter(RecordingPolicy(RecordMode.COLLISIONS), folder, meta={...},
                           edit_config=cfg.edits, model=core.model, risk=risk_fn)
    writer.finished(episode, base, log, final=final, drive=drive, meta={"seed": "..."})

Files are named by :func:`~marl_edit.record.policy.recording_name` (scenario, episode number,
outcome) in ``folder``; :attr:`EpisodeWriter.written` lists them. A write interrupted (Ctrl-C)
leaves no file under the final name: the recorder writes ``name.part`` and renames it when
closed, deleting the ``.part`` on an exception.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
from collections.abc import Callable, Mapping
from pathlib import Path

import torch

from marl_edit.edits.apply import EditConfig
from marl_edit.edits.log import EditLog, replay_steps
from marl_edit.errors import InputError
from marl_edit.record.policy import RecordingPolicy, outcome_label, recording_name
from marl_edit.record.recorder import EpisodeRecorder
from marl_edit.risk.model import RiskResult
from marl_edit.scenario import Scenario
from marl_edit.scenario.scenario import FIELDS
from marl_edit.sim.rollout import Rollout


def config_hash(config) -> str:
    """A short stable hash of a config (a dataclass, dict or anything ``repr`` describes): the
    first 12 hex digits of the SHA-256 of its JSON (sorted keys; enums and tuples by value)."""

    def plain(x):
        if dataclasses.is_dataclass(x) and not isinstance(x, type):
            return {f.name: plain(getattr(x, f.name)) for f in dataclasses.fields(x)}
        if isinstance(x, Mapping):
            return {str(k): plain(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [plain(v) for v in x]
        if hasattr(x, "value") and hasattr(type(x), "__members__"):  # an enum
            return plain(x.value)
        if isinstance(x, (str, int, float, bool)) or x is None:
            return x
        return repr(x)

    doc = json.dumps(plain(config), sort_keys=True)
    return hashlib.sha256(doc.encode()).hexdigest()[:12]


def rollout_row(out: Rollout, k: int) -> Rollout:
    """Row ``k`` of a batched rollout, as a B = 1 rollout."""
    return Rollout(**{f.name: getattr(out, f.name)[k : k + 1] for f in dataclasses.fields(out)})


def _same(a: Scenario, b: Scenario) -> bool:
    return all(torch.equal(getattr(a, k), getattr(b, k)) for k in FIELDS)


@contextlib.contextmanager
def _sigint_deferred():
    """Ctrl-C waits until the file in progress is written and closed (milliseconds): a
    KeyboardInterrupt raised inside rerun's log or flush calls can leave its stream's
    ``disconnect`` blocked for good (seen in CI: alive 120 s after SIGINT, stuck in
    ``rerun.sinks.disconnect``). POSIX main thread only; elsewhere nothing changes."""
    import signal
    import threading

    if (
        not hasattr(signal, "pthread_sigmask")
        or threading.current_thread() is not threading.main_thread()
    ):
        yield
        return
    old = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)  # a pending Ctrl-C is raised here


def write_episode(
    path: str | Path,
    base: Scenario,
    log: EditLog,
    *,
    meta: Mapping[str, str],
    edit_config: EditConfig = EditConfig(),
    model=None,
    risk: Callable[[Scenario], RiskResult] | None = None,
    final: Scenario | None = None,
    drive: Rollout | None = None,
    scenes: list[Scenario] | None = None,
) -> Path:
    """Write one episode to ``path`` (module docstring): the base on edit_step 0, each edit's
    scene (the log replayed on ``base`` with ``edit_config`` and ``model``, the episode's
    plausibility model) with its anchors (``risk`` of the scenes, one batched call over all of
    them, if given), the drive.

    ``final``: the episode's final scenario; the last replayed scene must equal it bit for bit,
    else :class:`~marl_edit.errors.InputError` (the log does not belong to this base / config).
    ``scenes``: the base and the scene after each edit, as the episode kept them (B = 1 each);
    given, they are used instead of a replay.
    """
    if base.batch_size != 1:
        raise InputError(f"recording {path}: the base scenario must have B = 1")
    if scenes is None:
        scenes = replay_steps(base, log, edit_config, model=model)
    elif len(scenes) < 1 or len(scenes) > len(log.records) + 1:
        raise InputError(
            f"recording {path}: {len(scenes)} scenes for {len(log.records)} edits "
            "(the base and one per edit)"
        )
    if final is not None and not _same(scenes[-1], final):
        raise InputError(
            f"recording {path}: the edit log of {log.base_id!r} does not replay to the episode's "
            "final scenario (another base, edit config or plausibility model?)"
        )
    verdicts = [None] * len(scenes)
    if risk is not None:
        batch = risk(Scenario.stack(scenes))
        verdicts = [risk_row(batch, k) for k in range(len(scenes))]
    with _sigint_deferred(), EpisodeRecorder(path, meta=meta) as rec:
        rec.base(scenes[0], risk=verdicts[0])
        for k, record in enumerate(log.records[: len(scenes) - 1]):
            rec.edit(k, scenes[k + 1], record, risk=verdicts[k + 1])
        if drive is not None:
            rec.drive(drive, scenes[-1])
    return Path(path)


def risk_row(result: RiskResult, k: int) -> RiskResult:
    """Row ``k`` of a batched :class:`~marl_edit.risk.model.RiskResult` (B = 1)."""
    out = {}
    for f in dataclasses.fields(result):
        v = getattr(result, f.name)
        if isinstance(v, torch.Tensor):
            v = v[k : k + 1]
        elif f.name == "anchors":
            v = v.index([k])
        out[f.name] = v
    return RiskResult(**out)


class EpisodeWriter:
    """Writes the finished episodes that ``policy`` keeps into ``folder`` (module docstring).

    ``meta``: metadata of every file (source, planner, config hash, ...); ``edit_config`` /
    ``model``: the episodes' edit config and plausibility model (for the replay);
    ``risk(scenarios, base_index)``: the anchors' verdict on scenes (a batch) of an episode of
    that base (None: no anchors drawn).
    """

    def __init__(
        self,
        policy: RecordingPolicy,
        folder: str | Path,
        *,
        meta: Mapping[str, str] | None = None,
        edit_config: EditConfig = EditConfig(),
        model=None,
        risk: Callable[[Scenario, int], RiskResult] | None = None,
    ):
        if not isinstance(policy, RecordingPolicy):
            raise InputError(f"EpisodeWriter: policy must be a RecordingPolicy, got {policy!r}")
        self.policy = policy
        self.folder = Path(folder)
        self.meta = {str(k): str(v) for k, v in (meta or {}).items()}
        self.edit_config = edit_config
        self.model = model
        self.risk = risk
        self.written: list[Path] = []
        """Files written so far, in order."""

    def finished(
        self,
        episode: int,
        base: Scenario,
        log: EditLog,
        *,
        base_index: int = -1,
        final: Scenario | None = None,
        drive: Rollout | None = None,
        meta: Mapping[str, str] | None = None,
        scenes: list[Scenario] | None = None,
    ) -> Path | None:
        """Episode ``episode`` (0-based, counted by the caller) ended: write it if the policy
        keeps it (decided now, knowing whether the drive collided). Returns the file or None.
        ``scenes``: the episode's scenes if it kept them (else the log is replayed)."""
        collided = None if drive is None else bool(drive.collided[0])
        if not self.policy.should_record(episode, collided):
            return None
        at_fault = None if drive is None else bool(drive.collided_at_fault[0])
        name = recording_name(log.base_id, episode, outcome_label(collided, at_fault))
        info = {**self.meta, "scenario_id": log.base_id, "episode": str(episode)}
        info.update({str(k): str(v) for k, v in (meta or {}).items()})
        risk = None
        if self.risk is not None:

            def risk(sc, _i=base_index):
                return self.risk(sc, _i)

        path = write_episode(
            self.folder / name,
            base,
            log,
            meta=info,
            edit_config=self.edit_config,
            model=self.model,
            risk=risk,
            final=final,
            drive=drive,
            scenes=scenes,
        )
        self.written.append(path)
        return path
