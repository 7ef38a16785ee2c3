"""``marl-edit view``, ``marl-edit recordings summarize``, ``marl-edit recordings png``: the
episode recordings (``.rrd``, :mod:`marl_edit.record`) opened in rerun's viewer, tabulated, and
drawn as a PNG. Everything printed or drawn is read back from the files themselves.

    marl-edit view FILE_OR_FOLDER [--dry-run]        # the newest .rrd of a folder
    marl-edit recordings summarize FOLDER [--json]
    marl-edit recordings png FILE [--out PNG]        # default: FILE with .png
"""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path
from typing import Annotated

import tyro

from marl_edit.errors import InputError
from marl_edit.jobs import outputs
from marl_edit.record.png import drawn_here, render_png
from marl_edit.record.reader import read_recording

SUFFIX = ".rrd"


def _path(value: str, what: str) -> Path:
    if not value:
        raise InputError(f"{what}: give a path")
    return Path(value)


def newest(path: Path) -> Path:
    """``path`` if it is a file, else the newest ``.rrd`` of folder ``path`` (by modification
    time, then name); InputError naming the path if there is none."""
    if path.is_file():
        return path
    if path.is_dir():
        files = [p for p in path.glob(f"*{SUFFIX}") if p.is_file()]
        if not files:
            raise InputError(f"{path}: no {SUFFIX} recording in this folder")
        return max(files, key=lambda p: (p.stat().st_mtime_ns, p.name))
    raise InputError(f"{path}: no such file or folder")


# ----------------------------------------------------------------------------- view
@dataclasses.dataclass(frozen=True)
class ViewConfig:
    """Open a recording (or a folder's newest) in the Rerun viewer that ships with rerun-sdk."""

    path: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="FILE_OR_FOLDER")] = ""
    """The .rrd file, or a folder (its newest .rrd is opened)."""
    dry_run: bool = False
    """Print the viewer's command line instead of starting it."""


def view_command(file: Path) -> list[str]:
    """The command that opens ``file`` in the viewer: ``python -m rerun FILE``."""
    return [sys.executable, "-m", "rerun", str(file)]


def run_view(cfg: ViewConfig) -> dict:
    file = newest(_path(cfg.path, "view"))
    cmd = view_command(file)
    if not cfg.dry_run:  # the viewer runs on after we return; we do not wait for it
        subprocess.Popen(cmd, stdin=subprocess.DEVNULL, start_new_session=True)
    return {"file": str(file), "command": cmd, "spawned": not cfg.dry_run}


def report_view(s: dict) -> str:
    cmd = " ".join(s["command"])
    return f"{'started' if s['spawned'] else 'would run'}: {cmd}"


# ----------------------------------------------------------------------------- summarize
@dataclasses.dataclass(frozen=True)
class SummarizeConfig:
    """Tabulate the recordings of a folder: scenario, episode, outcome, edits, collisions."""

    path: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="FOLDER")] = ""
    """The folder of .rrd recordings (or one .rrd file)."""


def run_summarize(cfg: SummarizeConfig) -> dict:
    path = _path(cfg.path, "recordings summarize")
    if path.is_dir():
        files = sorted(p for p in path.glob(f"*{SUFFIX}") if p.is_file())
        if not files:
            raise InputError(f"{path}: no {SUFFIX} recording in this folder")
    elif path.is_file():
        files = [path]
    else:
        raise InputError(f"{path}: no such file or folder")
    rows = []
    for f in files:
        rec = read_recording(f)
        o = rec.outcome
        rows.append(
            {
                "file": f.name,
                "scenario": rec.scenario_id,
                "episode": rec.episode,
                "outcome": o.label if o is not None else "nodrive",
                "edits": len(rec.edits),
                "accepted": sum(rec.accepted),
                "collided": bool(o is not None and o.collided),
                "at_fault": bool(o is not None and o.at_fault),
            }
        )
    return {
        "folder": str(path),
        "recordings": rows,
        "totals": {
            "recordings": len(rows),
            "edits": sum(r["edits"] for r in rows),
            "accepted": sum(r["accepted"] for r in rows),
            "collisions": sum(r["collided"] for r in rows),
            "at_fault": sum(r["at_fault"] for r in rows),
        },
    }


def report_summarize(s: dict) -> str:
    head = ("file", "scenario", "episode", "outcome", "edits", "accepted", "collisions")
    body = [
        (
            r["file"],
            r["scenario"],
            "-" if r["episode"] is None else str(r["episode"]),
            r["outcome"],
            str(r["edits"]),
            str(r["accepted"]),
            str(int(r["collided"])),
        )
        for r in s["recordings"]
    ]
    t = s["totals"]
    total = (
        "total",
        f"{t['recordings']} recordings",
        "",
        f"{t['at_fault']} at fault",
        str(t["edits"]),
        str(t["accepted"]),
        str(t["collisions"]),
    )
    width = [max(len(row[i]) for row in (head, *body, total)) for i in range(len(head))]

    def line(row) -> str:
        return "  ".join(c.ljust(w) for c, w in zip(row, width, strict=True)).rstrip()

    return "\n".join([line(head), *(line(r) for r in body), line(total)])


# ----------------------------------------------------------------------------- png
@dataclasses.dataclass(frozen=True)
class PngConfig:
    """Draw a recording's final bird's-eye view (lanes, regions, boxes, anchors, drive) as a PNG."""

    path: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="FILE")] = ""
    """The .rrd recording."""
    out: str | None = None
    """The PNG to write; None = the recording's name with .png."""


def run_png(cfg: PngConfig) -> dict:
    path = _path(cfg.path, "recordings png")
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    out = Path(cfg.out).expanduser() if cfg.out else path.with_suffix(".png")
    outputs.output_file("out", out, [path], ours=drawn_here)  # before any work
    rec = read_recording(path)
    render_png(rec, out)
    return {"file": str(path), "png": str(out), "bytes": out.stat().st_size}


def report_png(s: dict) -> str:
    return f"wrote {s['png']} ({s['bytes']} bytes) from {s['file']}"
