"""Suite scenarios: the one reader and writer of the replayable scenarios that ``stress``,
``generate`` and ``eval`` write and ``replay`` re-drives.

A suite scenario is a folder ``<NNNN>_<base id>/`` (:func:`folder_name`) of three files:

- ``scenario.json``: ``{"format": "marl-edit suite scenario", "version": 1, ...}`` and the
  entry: the base (``base_id``, ``base_index``, ``pool``), how to rebuild and re-drive it
  (``env_config``, ``traffic``, ``planner``), and the outcome recorded (``collided``,
  ``at_fault``, ``invalid``, ``first_collision``, ``collided_with``); jobs add their own fields
  (episode, n_safe, return, method, recording). :data:`SCHEMA` gives every field's type and
  range and :data:`REQUIRED` what a reader needs; a field it does not list is kept as it is,
  and every number in the file outside ``env_config`` must be finite (:func:`check_entry`;
  ``env_config`` is checked by the config classes it builds). A file without a header is read
  as version 1 (written before the header existed);
- ``edit_log.json``: the edit log (:mod:`marl_edit.edits.log`): replayed on the base it gives
  the final scenario bit for bit;
- ``final.scn.safetensors``: the final scenario (:mod:`marl_edit.scenario.io`).

:func:`write` writes a folder under a hidden name and renames it into place, so a reader never
sees a partial scenario; it refuses an existing folder unless told to replace it (a job
replaces only what it wrote itself), and writes only an entry that :func:`check_entry`
passes. :func:`read` checks the header and every field against :data:`SCHEMA`;
:meth:`SuiteScenario.final` checks the scene file and :meth:`SuiteScenario.log` the edit log
(:meth:`~marl_edit.edits.log.EditLog.from_json`: op codes, agent slots of the scene,
parameters) and its ``base_id``. Each refusal is a :class:`SuiteError` naming the file, the
field (a dotted path: ``return``, ``edits[3].agent``) and the value.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import math
import shutil
from pathlib import Path

from marl_edit.errors import MarlEditError, short_repr

FORMAT = "marl-edit suite scenario"
VERSION = 1
SCENARIO_FILE = "scenario.json"
LOG_FILE = "edit_log.json"
FINAL_FILE = "final.scn.safetensors"


class Kind(enum.Enum):
    """The JSON type of a ``scenario.json`` field; its value is how an error line names it."""

    STR = "a string"
    OPTIONAL_STR = "a string or null"
    INT = "a whole number"
    """A JSON integer (not a boolean, not 2.0)."""
    NUMBER = "a finite number"
    BOOL = "true or false"
    MAPPING = "a mapping"


@dataclasses.dataclass(frozen=True)
class Field:
    """One field of ``scenario.json``: its JSON type, whether a reader needs it, its range."""

    kind: Kind
    required: bool = False
    """Replay reads it (:data:`REQUIRED`)."""
    low: int | None = None
    """Smallest value of an int."""
    choices: tuple[str, ...] = ()
    """The values a string may take (empty: any)."""


def _traffic_modes() -> tuple[str, ...]:
    from marl_edit.sim.traffic import TrafficMode

    return tuple(m.value for m in TrafficMode)


SCHEMA = {
    "base_id": Field(Kind.STR, True),
    "pool": Field(Kind.STR),
    "base_index": Field(Kind.INT, True, low=0),
    "episode_seed": Field(Kind.INT, low=0),
    "planner": Field(Kind.STR, True),
    "checkpoint": Field(Kind.STR),
    "greedy": Field(Kind.BOOL),
    "method": Field(Kind.STR),
    "traffic": Field(Kind.STR, True, choices=_traffic_modes()),
    "collided": Field(Kind.BOOL, True),
    "at_fault": Field(Kind.BOOL, True),
    "invalid": Field(Kind.BOOL, True),
    "first_collision": Field(Kind.INT, True, low=-1),
    "collided_with": Field(Kind.INT, True),
    "env_config": Field(Kind.MAPPING, True),
    "n_safe_before": Field(Kind.INT, low=0),
    "n_safe_after": Field(Kind.INT, low=0),
    "return": Field(Kind.NUMBER),
    "edits": Field(Kind.INT, low=0),
    "recording": Field(Kind.OPTIONAL_STR),
    "episode": Field(Kind.INT, low=0),
    "contact": Field(Kind.STR),
}
"""Every field ``stress``, ``generate`` and ``eval`` write (:func:`entry`,
:mod:`marl_edit.evaluation.cells`). ``base_index`` is also checked against the pool by replay,
``env_config`` key by key where replay builds it (``marl_edit.config.build``).
``first_collision`` (a drive step, -1: none) and ``collided_with`` (the agent slot hit, >= 1;
-(1 + r) for region slot r; 0: none) are a recorded outcome: a well-typed one that the drive
does not give is reported by replay as differing, not refused."""
REQUIRED = tuple(k for k, f in SCHEMA.items() if f.required)
"""Fields of ``scenario.json`` that a reader needs (replay reads them)."""


class SuiteError(MarlEditError):
    """A suite folder or file cannot be read or written; the message names it and the field."""


@dataclasses.dataclass(frozen=True)
class SuiteScenario:
    """One suite scenario as read back."""

    folder: Path
    entry: dict
    """``scenario.json`` without its header."""

    def log(self, n_agents: int | None = None):
        """The edit log (:class:`~marl_edit.edits.log.EditLog`), checked
        (:meth:`~marl_edit.edits.log.EditLog.from_json`; its agent pointers and slots within
        ``n_agents`` slots where given: the final scene's) and of this scenario's ``base_id``."""
        from marl_edit.edits.log import EditLog

        f = self.folder / LOG_FILE
        try:
            text = f.read_text()
        except (OSError, ValueError) as e:
            raise SuiteError(f"{f}: not a readable edit log ({e})") from None
        try:
            log = EditLog.from_json(text, str(f), n_agents=n_agents)
        except MarlEditError as e:
            raise SuiteError(str(e)) from None
        want = self.entry.get("base_id")
        if want is not None and log.base_id != want:
            raise SuiteError(
                f"{f}: field 'base_id' is {short_repr(log.base_id)}, but {SCENARIO_FILE} has "
                f"base_id {short_repr(want)}"
            )
        return log

    def final(self, device: str = "cpu"):
        """The final scenario (:class:`~marl_edit.scenario.Scenario`, one row), checked
        (:func:`marl_edit.scenario.io.load`)."""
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

    check_entry(entry, f"suite entry {name}")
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
    except (OSError, ValueError, RecursionError) as e:
        raise SuiteError(f"{f}: not readable JSON ({e})") from None
    if not isinstance(data, dict):
        raise SuiteError(f"{f}: top level must be a mapping, got {short_repr(data)}")
    fmt, version = data.pop("format", FORMAT), data.pop("version", VERSION)
    if fmt != FORMAT:
        raise SuiteError(f"{f}: field 'format' is {short_repr(fmt)}, expected {FORMAT!r}")
    if type(version) is not int or version != VERSION:
        raise SuiteError(
            f"{f}: field 'version' is {short_repr(version)}; this marl-edit reads version {VERSION}"
        )
    missing = [k for k in REQUIRED if k not in data]
    if missing:
        raise SuiteError(
            f"{f}: field {missing[0]!r} is missing (written by an older marl-edit generate?)"
        )
    check_entry(data, str(f))
    return SuiteScenario(folder, data)


def check_entry(entry: dict, where: str) -> None:
    """Refuse an entry (``scenario.json`` without its header) that breaks :data:`SCHEMA`: a
    required field missing, a field of the wrong type or out of its range, a number that is not
    finite at any depth of any field but ``env_config`` (NaN or Infinity: JSON has neither,
    Python writes and reads both; ``env_config`` is its config classes' to check, and some of
    their knobs may be infinite: ``PerturbConfig.max_lateral_accel``). The :class:`SuiteError`
    names ``where``, the field and the value."""
    missing = [k for k in REQUIRED if k not in entry]
    if missing:
        raise SuiteError(f"{where}: field {missing[0]!r} is missing")
    for name, spec in SCHEMA.items():
        if name in entry:
            _check_field(where, name, entry[name], spec)
    bad = _first_non_finite({k: v for k, v in entry.items() if k != "env_config"})
    if bad is not None:
        raise SuiteError(
            f"{where}: field {bad[0]!r} is {short_repr(bad[1])}, expected {Kind.NUMBER.value}"
        )


def _check_field(where: str, name: str, v, spec: Field) -> None:
    kind = spec.kind
    is_int = isinstance(v, int) and not isinstance(v, bool)
    ok = {
        Kind.STR: isinstance(v, str),
        Kind.OPTIONAL_STR: v is None or isinstance(v, str),
        Kind.INT: is_int,
        Kind.NUMBER: is_int or (isinstance(v, float) and math.isfinite(v)),
        Kind.BOOL: isinstance(v, bool),
        Kind.MAPPING: isinstance(v, dict),
    }[kind]
    expected = kind.value
    if ok and spec.low is not None and v < spec.low:
        ok, expected = False, f"{kind.value} >= {spec.low}"
    if ok and spec.choices and v not in spec.choices:
        ok, expected = False, f"one of {list(spec.choices)}"
    if not ok:
        raise SuiteError(f"{where}: field {name!r} is {short_repr(v)}, expected {expected}")


def _first_non_finite(data) -> tuple[str, float] | None:
    """The dotted path and value of the first float that is NaN or infinite in ``data`` (JSON
    values, walked in document order without recursion), or None."""
    stack = [("", data)]
    while stack:
        path, v = stack.pop()
        if isinstance(v, float) and not math.isfinite(v):
            return path, v
        if isinstance(v, dict):
            items = [(f"{path}.{k}" if path else str(k), x) for k, x in v.items()]
        elif isinstance(v, list):
            items = [(f"{path}[{i}]", x) for i, x in enumerate(v)]
        else:
            continue
        stack.extend(reversed(items))
    return None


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


def pool_for(env_config: dict, where: Path, cache: dict):
    """The pool and env config an entry's ``env_config`` names, built once per pool in
    ``cache``; a config or pool that does not build is a :class:`SuiteError` naming ``where``."""
    from marl_edit.config import ConfigError, build
    from marl_edit.env import EnvConfig, load_pool

    try:
        cfg = build(EnvConfig, env_config, "env_config")
    except ConfigError as e:  # the file first, then the config's own line (the dotted key)
        raise SuiteError(f"{where}: {e}") from None
    key = json.dumps(
        {k: env_config.get(k) for k in ("pool", "pool_size", "pool_seed", "max_agents")},
        sort_keys=True,
        default=str,
    )
    if key not in cache:
        try:
            cache[key] = (load_pool(cfg), cfg)
        except MarlEditError as e:  # every scenario of this pool is refused, it is built once
            cache[key] = SuiteError(f"{where}: env_config: {e}")
    if isinstance(cache[key], SuiteError):
        raise cache[key]
    pool, _ = cache[key]
    return pool, cfg
