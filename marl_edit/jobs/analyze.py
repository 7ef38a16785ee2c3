"""``marl-edit analyze`` and ``marl-edit explain``: a suite's failures classified, attributed and
minimised (:mod:`marl_edit.analysis`), and one failure's story.

    marl-edit analyze DIR [--out DIR/analysis] [--no-minimise]
    marl-edit explain DIR/suite/<id>

``analyze`` takes every scenario of ``DIR/suite`` (a ``marl-edit stress``, ``generate`` or
``eval`` output, or the suite folder itself) apart and writes into its own folder (default
``DIR/analysis``, claimed like every job's output: new, empty or its own):

- ``analysis.json``: per scenario its mode and evidence, the party hit and the edits that made
  it, the applied, necessary and minimal edits (record indices of its ``edit_log.json``), each
  applied edit's effect in metres and m/s, the cost; the suite's mode table;
- ``analysis.md``: the mode table and each scenario's story;
- ``minimal/<id>.edit_log.json``: each scenario's minimal log; on the scenario's base it
  replays (``edits.log.replay``) to a failure of the same mode and fault;
- ``pictures/<id>.png``: each cluster representative's bird's-eye view, from its recording.

``explain`` prints one scenario's story, from ``analysis.json`` beside its suite where that
holds it, else analysed on the spot (a few batched drives; nothing is written).
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path
from typing import Annotated

import tyro

from marl_edit.errors import InputError

JOB = "analyze"
FILE = "analysis.json"


@dataclasses.dataclass(frozen=True)
class Config:
    """Classify, attribute and minimise the failures of a suite (marl-edit analyze DIR)."""

    path: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="SUITE")] = ""
    """A job's output folder (with suite/), a suite folder, or one suite scenario."""
    out: str | None = None
    """Where to write analysis.json, analysis.md and minimal/ (default: SUITE/analysis, or
    beside the suite folder)."""
    minimise: bool = True
    """Search each failure's minimal sub-log (ddmin: a few batched drives per failure)."""
    quiet: bool = False
    """No progress line per scenario."""


def _suite_root(path: Path) -> Path:
    """The folder that holds ``suite/`` (or the suite folder's parent)."""
    if (path / "suite").is_dir():
        return path
    if (path / "scenario.json").is_file():
        return path.parent.parent if path.parent.name == "suite" else path.parent
    return path.parent if path.name == "suite" else path


def run(cfg: Config) -> dict:
    if not cfg.path.strip():
        raise InputError("analyze: give a suite (a job's output folder or its suite/)")
    path = Path(cfg.path).expanduser()
    if not path.exists():
        raise InputError(f"analyze: {path}: no such file or folder")
    out = Path(cfg.out).expanduser() if cfg.out else _suite_root(path) / "analysis"

    return {**write_analysis(path, out, minimise=cfg.minimise, quiet=cfg.quiet), "out": str(out)}


def write_analysis(path: Path, out: Path, *, minimise: bool = True, quiet: bool = False) -> dict:
    """Analyse the suite at ``path`` into folder ``out`` (claimed for this job: new, empty or
    its own): ``analysis.json``, ``analysis.md``, ``minimal/`` and, for each cluster's
    representative with a recording, ``pictures/<id>.png`` (its bird's-eye view). Returns the
    analysis (:func:`~marl_edit.analysis.suite.analyze_suite`) with ``pictures``."""
    from marl_edit.analysis.story import story
    from marl_edit.analysis.suite import analyze_suite, markdown
    from marl_edit.files import atomic_text
    from marl_edit.jobs import outputs

    def progress(i, n, row):
        if not quiet:
            print(f"analyze: {i}/{n} {row['scenario']}: {row['mode']}", file=sys.stderr)

    with outputs.claimed("out", out, JOB) as claim:
        s = analyze_suite(path, minimise=minimise, progress=progress)
        minimal = claim.path / "minimal"
        minimal.mkdir(exist_ok=True)
        for r in s["scenarios"]:
            atomic_text(minimal / f"{r['scenario']}.edit_log.json", r["minimal_log"] + "\n")
        s["pictures"] = _pictures(s, path, claim.path / "pictures")
        text = markdown(s) + "\n" + "\n\n".join(story(r) for r in s["scenarios"]) + "\n"
        atomic_text(claim.path / "analysis.md", text)
        atomic_text(claim.path / FILE, json.dumps(s, indent=1, allow_nan=False) + "\n")
    return s


def _pictures(s: dict, path: Path, folder: Path) -> dict[str, str]:
    """Each cluster representative's bird's-eye PNG, drawn from its recording where the suite
    entry names one that exists (``recordings png``); scenario -> file."""
    from marl_edit import suite
    from marl_edit.record import read_recording
    from marl_edit.record.png import render_png

    root = _suite_root(path)
    out = {}
    for g in s["clusters"]:
        name = g["representative"]
        entry = root / "suite" / name / suite.SCENARIO_FILE
        try:
            rec = json.loads(entry.read_text()).get("recording")
        except (OSError, ValueError):
            continue
        if not rec:
            continue
        rec = Path(rec) if Path(rec).is_absolute() else root / rec
        if not rec.is_file():
            continue
        folder.mkdir(exist_ok=True)
        try:
            out[name] = str(render_png(read_recording(rec), folder / f"{name}.png"))
        except Exception:  # noqa: BLE001 - a picture never costs the analysis
            continue
    return out


def report(s: dict) -> str:
    from marl_edit.analysis.suite import markdown

    return markdown(s) + f"\nwritten: {s['out']}/analysis.json, analysis.md, minimal/\n"


@dataclasses.dataclass(frozen=True)
class ExplainConfig:
    """Tell one failure's story: its mode, adversary, necessary and minimal edits, and cost."""

    path: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="SUITE/ID")] = ""
    """One suite scenario folder (DIR/suite/<id>)."""


def run_explain(cfg: ExplainConfig) -> dict:
    from marl_edit.analysis.story import story
    from marl_edit.analysis.suite import analyze_suite

    path = Path(cfg.path).expanduser()
    if not (path / "scenario.json").is_file():
        raise InputError(f"explain: {path}: not a suite scenario (no scenario.json)")
    saved = _suite_root(path) / "analysis" / FILE
    row = None
    if saved.is_file():
        try:
            rows = json.loads(saved.read_text())["scenarios"]
        except (OSError, ValueError, KeyError, TypeError):
            rows = []
        row = next((r for r in rows if r.get("scenario") == path.name), None)
    source = str(saved) if row is not None else "analysed now"
    if row is None:
        s = analyze_suite(path)
        if s["refused"]:
            raise InputError(s["refused"][0]["error"])
        row = s["scenarios"][0]
    return {"scenario": path.name, "source": source, "row": row, "story": story(row)}


def report_explain(s: dict) -> str:
    return s["story"] + f"\n(from {s['source']})"
