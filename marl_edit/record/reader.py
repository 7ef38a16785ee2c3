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
import os
import warnings
from pathlib import Path

import numpy as np

from marl_edit.errors import InputError
from marl_edit.record import palette as C

ROW_ID = "rerun.controls.RowId"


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
    if hasattr(v, "total_seconds"):
        return round(float(v.total_seconds()), 9)
    return int(v) if v is not None else None


def read_rows(path: str | os.PathLike) -> dict[str, list[Row]]:
    """Entity path (without the leading ``/``) -> its rows in logging order."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"recording {p}: no such file")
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


def _strips(row: Row | None) -> list[np.ndarray]:
    if row is None:
        return []
    return [
        np.asarray(s, dtype=np.float64).reshape(-1, 2)
        for s in row.data.get("LineStrips2D:strips") or []
    ]


def _color(row: Row) -> tuple[int, int, int, int]:
    return C.unpack(int((row.data.get("LineStrips2D:colors") or [0])[0]))


def _doc(rows: list[Row], where: str) -> dict:
    text = rows[-1].data.get("TextDocument:text") if rows else None
    if not text:
        raise InputError(f"{where}: missing")
    try:
        return json.loads(text[0])
    except (json.JSONDecodeError, TypeError) as e:
        raise InputError(f"{where}: not JSON ({e})") from None


def read_recording(path: str | os.PathLike) -> Recording:
    """The :class:`Recording` of ``path`` (module docstring)."""
    p = Path(path)
    rows = read_rows(p)
    if "meta" not in rows:
        raise InputError(f"recording {p}: not a marl-edit recording (no 'meta' entity)")
    meta = {str(k): str(v) for k, v in _doc(rows["meta"], f"recording {p}: entity 'meta'").items()}
    outcome = None
    if "outcome" in rows:
        o = _doc(rows["outcome"], f"recording {p}: entity 'outcome'")
        outcome = Outcome(
            bool(o["collided"]),
            bool(o["at_fault"]),
            int(o["collided_with"]),
            int(o["first_collision"]),
        )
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

    rewards = {e.split("/", 1)[1]: scalars(e) for e in rows if e.startswith("reward/")}
    boxes, box_colors, anchors, anchor_colors = {}, {}, {}, {}
    now = _last(rows.get("world/now", []), "LineStrips2D:strips")  # the last edit_step's boxes
    if now is not None:
        slots = now.data.get("LineStrips2D:class_ids") or []
        colors = now.data.get("LineStrips2D:colors") or []
        for i, (slot, strip) in enumerate(zip(slots, _strips(now), strict=True)):
            boxes[int(slot)] = strip
            box_colors[int(slot)] = C.unpack(int(colors[min(i, len(colors) - 1)]))
    av = _last(rows.get("world/av", []), "LineStrips2D:strips")
    if av is not None and _strips(av):
        boxes[0], box_colors[0] = _strips(av)[0], _color(av)
    for entity, rs in rows.items():
        parts = entity.split("/")
        if len(parts) == 4 and parts[:3] == ["world", "av", "anchors"]:
            row = _last(rs, "LineStrips2D:strips")
            if row is not None and _strips(row):
                anchors[int(parts[3])], anchor_colors[int(parts[3])] = _strips(row)[0], _color(row)
    driven = _strips(_last(rows.get("world/av/rollout", []), "LineStrips2D:strips"))
    timelines = sorted({t for rs in rows.values() for r in rs for t in r.times})
    return Recording(
        path=str(p),
        meta=meta,
        edits=edits,
        accepted=accepted,
        rewards=rewards,
        n_safe=tuple(int(round(x)) for x in scalars("risk/n_safe")),
        lanes=tuple(_strips(rows["world/lanes"][-1])) if rows.get("world/lanes") else (),
        regions=tuple(_strips(_last(rows.get("world/regions", []), "LineStrips2D:strips"))),
        boxes=dict(sorted(boxes.items())),
        box_colors=dict(sorted(box_colors.items())),
        anchors=dict(sorted(anchors.items())),
        anchor_colors=dict(sorted(anchor_colors.items())),
        driven=driven[0] if driven else None,
        outcome=outcome,
        timelines=tuple(timelines),
    )
