"""Suite scenarios: the one reader and writer of the replayable scenarios that ``stress``,
``generate`` and ``eval`` write and ``replay`` re-drives.

A suite scenario is a folder ``<NNNN>_<base id>/`` (:func:`folder_name`) of three files:

- ``scenario.json``: ``{"format": "marl-edit suite scenario", "version": 1, ...}`` and the
  entry: the base (``base_id``, ``base_index``, ``pool``), how to rebuild and re-drive it
  (``env_config``, ``traffic``, ``planner``), and the outcome recorded (``collided``,
  ``at_fault``, ``invalid``, ``first_collision``, ``collided_with``); jobs add their own fields
  (episode, n_safe, return, method, recording). :data:`REQUIRED` lists what a reader needs.
  A file without a header is read as version 1 (written before the header existed);
- ``edit_log.json``: the edit log (:mod:`marl_edit.edits.log`): replayed on the base it gives
  the final scenario bit for bit;
- ``final.scn.safetensors``: the final scenario (:mod:`marl_edit.scenario.io`).

:func:`write` writes a folder under a hidden name and renames it into place, so a reader never
sees a partial scenario; it refuses an existing folder unless told to replace it (a job
replaces only what it wrote itself). :func:`read` checks the header and the fields and names
the file and field it refuses.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

from marl_edit.errors import MarlEditError

FORMAT = "marl-edit suite scenario"
VERSION = 1
SCENARIO_FILE = "scenario.json"
LOG_FILE = "edit_log.json"
FINAL_FILE = "final.scn.safetensors"
REQUIRED = (
    "base_id",
    "base_index",
    "planner",
    "traffic",
    "collided",
    "at_fault",
    "invalid",
    "first_collision",
    "collided_with",
    "env_config",
)
"""Fields of ``scenario.json`` that a reader needs (replay reads them)."""


class SuiteError(MarlEditError):
    """A suite folder or file cannot be read or written; the message names it and the field."""


@dataclasses.dataclass(frozen=True)
class SuiteScenario:
    """One suite scenario as read back."""

    folder: Path
    entry: dict
    """``scenario.json`` without its header."""

    def log(self):
        """The edit log (:class:`~marl_edit.edits.log.EditLog`)."""
        from marl_edit.edits.log import EditLog

        f = self.folder / LOG_FILE
        try:
            return EditLog.from_json(f.read_text())
        except (OSError, ValueError) as e:
            raise SuiteError(f"{f}: not a readable edit log ({e})") from None

    def final(self, device: str = "cpu"):
        """The final scenario (:class:`~marl_edit.scenario.Scenario`, one row)."""
        from marl_edit.scenario import io as scenario_io

        return scenario_io.load(self.folder / FINAL_FILE, device)


def folder_name(index: int, base_id: str) -> str:
    """``<NNNN>_<base id>`` (the id made safe for a file name)."""
    from marl_edit.record.policy import sanitise

    return f"{index:04d}_{sanitise(base_id)}"


def write(
    suite: Path, name: str, entry: dict, log_json: str, final, *, replace: bool = False
) -> Path:
    """Write suite scenario ``suite/name`` (module docstring) from its ``entry``, its edit log's
    JSON text and its ``final`` scenario (one row); returns the folder. An existing folder is
    a :class:`SuiteError` unless ``replace`` (then it is swapped for the new one)."""
    from marl_edit.files import atomic_text
    from marl_edit.scenario import io as scenario_io

    missing = [k for k in REQUIRED if k not in entry]
    if missing:
        raise SuiteError(f"suite entry {name}: field {missing[0]!r} is missing")
    suite = Path(suite)
    target = suite / name
    if target.exists() and not replace:
        raise SuiteError(f"{target} exists already (nothing is overwritten)")
    tmp = suite / f".{name}.partial"
    old = suite / f".{name}.old"
    try:
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        scenario_io.save(final.to("cpu"), tmp / FINAL_FILE)
        atomic_text(tmp / LOG_FILE, log_json)
        header = {"format": FORMAT, "version": VERSION}
        atomic_text(tmp / SCENARIO_FILE, json.dumps({**header, **entry}, indent=1))
        if target.exists():
            target.rename(old)
        tmp.rename(target)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.rmtree(old, ignore_errors=True)
    return target


def read(folder: Path) -> SuiteScenario:
    """A suite scenario folder, its ``scenario.json`` checked (module docstring)."""
    folder = Path(folder)
    f = folder / SCENARIO_FILE
    try:
        data = json.loads(f.read_text())
    except (OSError, ValueError) as e:
        raise SuiteError(f"{f}: not readable JSON ({e})") from None
    if not isinstance(data, dict):
        raise SuiteError(f"{f}: top level must be a mapping")
    fmt, version = data.pop("format", FORMAT), data.pop("version", VERSION)
    if fmt != FORMAT:
        raise SuiteError(f"{f}: field 'format' is {fmt!r}, expected {FORMAT!r}")
    if version != VERSION:
        raise SuiteError(
            f"{f}: field 'version' is {version!r}; this marl-edit reads version {VERSION}"
        )
    missing = [k for k in REQUIRED if k not in data]
    if missing:
        raise SuiteError(
            f"{f}: field {missing[0]!r} is missing (written by an older marl-edit generate?)"
        )
    return SuiteScenario(folder, data)


def folders(path: Path) -> list[Path]:
    """The scenario folders ``path`` names: itself, its children, or ``path/suite``'s (hidden
    folders, a write under way, left out)."""
    path = Path(path)
    if (path / SCENARIO_FILE).is_file():
        return [path]
    for root in (path, path / "suite"):
        found = sorted(
            p
            for p in root.glob("*")
            if not p.name.startswith(".") and (p / SCENARIO_FILE).is_file()
        )
        if found:
            return found
    if not path.exists():
        raise SuiteError(f"path: no such folder {path}")
    raise SuiteError(f"path: {path} holds no suite scenario ({SCENARIO_FILE} folders)")


def entry(env, res, b: int, k: int, *, planner, checkpoint, greedy, ret, recording) -> dict:
    """The suite entry of finished row ``b`` (row ``k`` of
    ``res.final_scenario``) of an ``EditorVecEnv`` step result: the base, the env config and
    traffic (they rebuild and re-drive it: ``marl-edit replay``), the outcome, n_safe before /
    after, the return, the edits and the recording."""
    from marl_edit.config import to_dict
    from marl_edit.env.core import EDIT_INDEX_BITS

    log, drive = res.finished_logs[b], res.final_rollout
    return {
        "base_id": log.base_id,
        "pool": str(env.cfg.pool_spec),
        "base_index": int(res.base_index[b]),
        "episode_seed": int(res.seed[b]) >> EDIT_INDEX_BITS,
        "planner": planner,
        "checkpoint": str(checkpoint),
        "greedy": greedy,
        "collided": bool(res.collided[b]),
        "at_fault": bool(res.collided_at_fault[b]),
        "invalid": bool(res.invalid[b]),
        "traffic": env.core.traffic.value,
        "first_collision": int(drive.first_collision[k]) if drive is not None else -1,
        "collided_with": int(drive.collided_with[k]) if drive is not None else 0,
        "env_config": to_dict(env.cfg),
        "n_safe_before": int(res.n_safe_base[b]),
        "n_safe_after": int(res.n_safe[b]),
        "return": round(ret, 6),
        "edits": len(log.records),
        "recording": str(recording) if recording is not None else None,
    }
