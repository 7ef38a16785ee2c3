"""Reads a recording back with rerun's own reader (``rerun.chunk.RrdReader``, offline).

:func:`read_rows` gives every row of the recording store, per entity, in logging order (rerun's
RowIds, which are time-based, are dropped, so two recordings of the same input compare equal);
:func:`read_recording` turns them into a :class:`Recording`: what ``recordings summarize`` and
``recordings png`` show, all of it from the file. A missing, corrupt or non-rrd file, or one
that is not a marl-edit recording (no ``meta``), raises :class:`~marl_edit.errors.InputError`
naming the file.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import warnings
from pathlib import Path

import numpy as np

from marl_edit.errors import InputError
from marl_edit.record import palette as C

ROW_ID = "rerun.controls.RowId"
FOOTER = b"RRF2FOOT"
"""What the last bytes of a closed .rrd file hold (rerun's footer; a truncated file lacks it)."""
MAX_COORD = 1e8
"""The largest coordinate a recording's geometry may hold [m] (100 000 km: beyond any map's
coordinates, UTM's included)."""


@dataclasses.dataclass(frozen=True)
class Row:
    """One logged row: its timelines and components (``Archetype:field`` -> value)."""

    static: bool
    times: dict[str, object]
    """Timeline -> value (``edit_step``: int; ``sim_time``: seconds as float)."""
    data: dict[str, object]


@dataclasses.dataclass(frozen=True)
class Outcome:
    """The planner's drive of the final scenario."""

    collided: bool
    at_fault: bool
    collided_with: int
    """Agent slot hit (>= 1), -(1 + r) for region r, 0 none."""
    first_collision: int
    """First drive step with a collision, -1 none."""

    @property
    def label(self) -> str:
        """``atfault`` / ``collision`` / ``safe``."""
        return "atfault" if self.at_fault else ("collision" if self.collided else "safe")


@dataclasses.dataclass(frozen=True)
class Recording:
    """What a recording holds, read back. Arrays are float64 [m]."""

    path: str
    meta: dict[str, str]
    edits: tuple[str, ...]
    """TextLog lines of ``edits``, in order."""
    accepted: tuple[bool, ...]
    """Per edit: accepted (TextLog level INFO) or rejected (WARN)."""
    rewards: dict[str, tuple[float, ...]]
    """``reward/<term>`` -> its value per edit (edit_step 1..); ``total`` included."""
    n_safe: tuple[int, ...]
    """``risk/n_safe`` per logged edit_step (0 = base)."""
    lanes: tuple[np.ndarray, ...]
    """Lane centrelines, each [P, 2]."""
    regions: tuple[np.ndarray, ...]
    """Final undrivable regions, each a closed polygon [5, 2]."""
    boxes: dict[int, np.ndarray]
    """Agent slot -> its final box at t_now, closed [5, 2] (0 = the AV)."""
    box_colors: dict[int, tuple[int, int, int, int]]
    """Agent slot -> RGBA of that box."""
    anchors: dict[int, np.ndarray]
    """Anchor m -> its final path [H + 1, 2]."""
    anchor_colors: dict[int, tuple[int, int, int, int]]
    driven: np.ndarray | None
    """The AV's driven path [H + 1, 2]; None if no drive was recorded."""
    outcome: Outcome | None
    timelines: tuple[str, ...]
    """Every timeline that occurs in the file."""

    @property
    def anchor_safe(self) -> dict[int, bool]:
        """Anchor m -> safe (green)."""
        return {m: c == C.SAFE for m, c in self.anchor_colors.items()}

    @property
    def episode(self) -> int | None:
        """The episode number of the metadata (None if absent or not a number)."""
        text = self.meta.get("episode", "")
        return int(text) if text.isdigit() else None

    @property
    def scenario_id(self) -> str:
        return self.meta.get("scenario_id", "")


def _time(v) -> object:
    """A timeline's value: seconds (float) of a duration, an int of a sequence; a date (rerun's
    own ``log_time``, which our recordings switch off) as seconds since the epoch."""
    if v is None:
        return None
    if hasattr(v, "total_seconds"):
        return round(float(v.total_seconds()), 9)
    if hasattr(v, "timestamp"):
        return round(float(v.timestamp()), 9)
    return int(v)


def read_rows(path: str | os.PathLike) -> dict[str, list[Row]]:
    """Entity path (without the leading ``/``) -> its rows in logging order."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"recording {p}: no such file")
    with open(p, "rb") as f:  # a closed recording ends with rerun's footer; rerun would read a
        f.seek(max(0, p.stat().st_size - 64))  # truncated file up to its last whole message
        if FOOTER not in f.read():
            raise InputError(
                f"recording {p}: not a complete .rrd file (no end-of-file footer: truncated, "
                "or not a recording)"
            )
    try:
        from rerun.chunk import RrdReader

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            reader = RrdReader(p)
            if not reader.recordings():
                raise InputError(f"recording {p}: no recording in the file (corrupt or truncated)")
            chunks = list(reader.stream())
    except InputError:
        raise
    except Exception as e:  # rerun raises RuntimeError / ValueError on non-rrd data
        raise InputError(
            f"recording {p}: not a readable .rrd file ({' '.join(str(e).split())})"
        ) from None
    keyed: dict[str, list[tuple[bytes, Row]]] = {}
    for chunk in chunks:
        names = set(chunk.timeline_names)
        for r in chunk.to_record_batch().to_pylist():
            rid = r.pop(ROW_ID, b"")
            times = {k: _time(r.pop(k)) for k in list(r) if k in names}
            times = {k: v for k, v in times.items() if v is not None}
            row = Row(chunk.is_static, times, {k: v for k, v in r.items() if v is not None})
            keyed.setdefault(chunk.entity_path.lstrip("/"), []).append((rid, row))
    return {
        e: [row for _, row in sorted(rows, key=lambda x: x[0])] for e, rows in sorted(keyed.items())
    }


def _last(rows: list[Row], key: str):
    """The last row without a sim_time on the last edit_step any row of ``rows`` has (what the
    viewer shows at that edit_step), if it holds ``key``; else None."""
    if not rows:
        return None
    top = max(r.times.get("edit_step", -1) for r in rows)
    last = None
    for r in rows:  # what the viewer shows at that edit_step: its last row without a sim_time
        if r.times.get("edit_step", -1) == top and "sim_time" not in r.times:
            last = r
    if last is None or key not in last.data:  # cleared
        return None
    return last


def _strips(row: Row | None, where: str = "recording") -> list[np.ndarray]:
    """The row's line strips, each [P, 2] float64 [m]; a NaN, an inf or a coordinate beyond
    :data:`MAX_COORD` raises naming ``where`` (a picture of it would be empty or fail)."""
    if row is None:
        return []
    out = [
        np.asarray(s, dtype=np.float64).reshape(-1, 2)
        for s in row.data.get("LineStrips2D:strips") or []
    ]
    for s in out:
        if not np.isfinite(s).all() or (np.abs(s) > MAX_COORD).any():
            raise InputError(
                f"{where}: a line strip holds a coordinate that is not finite or beyond "
                f"{MAX_COORD:g} m"
            )
    return out


def _color(row: Row) -> tuple[int, int, int, int]:
    return C.unpack(int((row.data.get("LineStrips2D:colors") or [0])[0]))


def _doc(rows: list[Row], where: str) -> dict:
    """The JSON object of an entity's last TextDocument (NaN and inf refused)."""
    text = rows[-1].data.get("TextDocument:text") if rows else None
    if not text:
        raise InputError(f"{where}: missing")

    def constant(name: str):
        raise ValueError(f"{name} is not a JSON number")

    try:
        doc = json.loads(text[0], parse_constant=constant)
    except (json.JSONDecodeError, TypeError, ValueError) as e:
        raise InputError(f"{where}: not JSON ({' '.join(str(e).split())})") from None
    if not isinstance(doc, dict):
        raise InputError(f"{where}: not a JSON object (got {type(doc).__name__})")
    return doc


def _outcome(o: dict, where: str) -> Outcome:
    """An :class:`Outcome` from the ``outcome`` document, each field of its JSON type."""
    fields = {"collided": bool, "at_fault": bool, "collided_with": int, "first_collision": int}
    for key, tp in fields.items():
        v = o.get(key)
        if not isinstance(v, tp) or (tp is int and isinstance(v, bool)):
            raise InputError(f"{where}: field {key!r} is {v!r}, expected a JSON {tp.__name__}")
    return Outcome(o["collided"], o["at_fault"], o["collided_with"], o["first_collision"])


def read_recording(path: str | os.PathLike) -> Recording:
    """The :class:`Recording` of ``path`` (module docstring)."""
    p = Path(path)
    rows = read_rows(p)
    if "meta" not in rows:
        raise InputError(f"recording {p}: not a marl-edit recording (no 'meta' entity)")
    meta = {str(k): str(v) for k, v in _doc(rows["meta"], f"recording {p}: entity 'meta'").items()}
    outcome = None
    if "outcome" in rows:
        where = f"recording {p}: entity 'outcome'"
        outcome = _outcome(_doc(rows["outcome"], where), where)
    edit_rows = [r for r in rows.get("edits", []) if "TextLog:text" in r.data]
    edit_rows.sort(key=lambda r: r.times.get("edit_step", 0))
    edits = tuple(r.data["TextLog:text"][0] for r in edit_rows)
    accepted = tuple((r.data.get("TextLog:level") or ["INFO"])[0] == "INFO" for r in edit_rows)

    def scalars(entity: str) -> tuple[float, ...]:
        rs = sorted(
            (r for r in rows.get(entity, []) if "Scalars:scalars" in r.data),
            key=lambda r: r.times.get("edit_step", 0),
        )
        return tuple(float(r.data["Scalars:scalars"][0]) for r in rs)

    def strips(entity: str, row: Row | None) -> list[np.ndarray]:
        return _strips(row, f"recording {p}: entity {entity!r}")

    n_safe = scalars("risk/n_safe")
    bad = [x for x in n_safe if not (math.isfinite(x) and x >= 0)]
    if bad:
        raise InputError(f"recording {p}: entity 'risk/n_safe' holds {bad[0]}, expected a count")

    rewards = {e.split("/", 1)[1]: scalars(e) for e in rows if e.startswith("reward/")}
    boxes, box_colors, anchors, anchor_colors = {}, {}, {}, {}
    now = _last(rows.get("world/now", []), "LineStrips2D:strips")  # the last edit_step's boxes
    if now is not None:
        slots = now.data.get("LineStrips2D:class_ids") or []
        colors = now.data.get("LineStrips2D:colors") or []
        boxes_now = strips("world/now", now)
        if len(slots) != len(boxes_now) or (boxes_now and not colors):
            raise InputError(
                f"recording {p}: entity 'world/now' has {len(boxes_now)} boxes, {len(slots)} "
                f"slots and {len(colors)} colours"
            )
        for i, (slot, strip) in enumerate(zip(slots, boxes_now, strict=True)):
            boxes[int(slot)] = strip
            box_colors[int(slot)] = C.unpack(int(colors[min(i, len(colors) - 1)]))
    av = _last(rows.get("world/av", []), "LineStrips2D:strips")
    if av is not None and strips("world/av", av):
        boxes[0], box_colors[0] = strips("world/av", av)[0], _color(av)
    for entity, rs in rows.items():
        parts = entity.split("/")
        if len(parts) == 4 and parts[:3] == ["world", "av", "anchors"]:
            if not parts[3].isdigit():
                raise InputError(f"recording {p}: entity {entity!r} is not an anchor number")
            row = _last(rs, "LineStrips2D:strips")
            if row is not None and strips(entity, row):
                m = int(parts[3])
                anchors[m], anchor_colors[m] = strips(entity, row)[0], _color(row)
    driven = strips(
        "world/av/rollout", _last(rows.get("world/av/rollout", []), "LineStrips2D:strips")
    )
    timelines = sorted({t for rs in rows.values() for r in rs for t in r.times})
    return Recording(
        path=str(p),
        meta=meta,
        edits=edits,
        accepted=accepted,
        rewards=rewards,
        n_safe=tuple(int(round(x)) for x in n_safe),
        lanes=tuple(strips("world/lanes", rows["world/lanes"][-1]))
        if rows.get("world/lanes")
        else (),
        regions=tuple(
            strips("world/regions", _last(rows.get("world/regions", []), "LineStrips2D:strips"))
        ),
        boxes=dict(sorted(boxes.items())),
        box_colors=dict(sorted(box_colors.items())),
        anchors=dict(sorted(anchors.items())),
        anchor_colors=dict(sorted(anchor_colors.items())),
        driven=driven[0] if driven else None,
        outcome=outcome,
        timelines=tuple(timelines),
    )
