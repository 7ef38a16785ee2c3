"""Record the default jobs' outputs and compare two recordings, timing fields aside.

    python tools/behaviour_check.py record DIR     # stress (default), eval (configs/eval_ci.yaml),
                                                   # cotrain (configs/cotrain_ci.yaml) into DIR
    python tools/behaviour_check.py compare A B    # every compared file of A equals B's

A refactoring that must not change behaviour is checked by recording on the old commit, then on
the new one, and comparing. Compared: the stress ``report.json`` and every suite scenario
(``scenario.json``, ``edit_log.json``, ``final.scn.safetensors``: its tensors and metadata, as
safetensors orders the metadata of a file at random), the eval ``table.json``, the
cotrain ``report.json``. Left out of the comparison, as they differ from run to run: wall times
(``seconds``, ``wall_s``), the output folders (``out``, ``output``; the recording folder's
path is written as ``{DIR}`` elsewhere), and the files' schema headers (top-level ``format`` / ``version``, which the files before the
suite schema and the report's version did not have). Exit code 1 and the differing paths when
anything else differs.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
JOBS = {
    "stress": ["stress", "--out", "{dir}/stress"],
    "eval": ["eval", "--config", str(ROOT / "configs/eval_ci.yaml"), "--out", "{dir}/eval"],
    "cotrain": [
        "cotrain",
        "--config",
        str(ROOT / "configs/cotrain_ci.yaml"),
        "--output",
        "{dir}/cotrain",
    ],
}
TIMING = {"seconds", "wall_s", "out", "output"}
"""Keys left out at any depth."""
HEADER = {"format", "version"}
"""Top-level keys left out: a file's schema header (the files before the suite schema and the
stress report's version had none)."""


def record(folder: Path) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    for name, args in JOBS.items():
        argv = [sys.executable, "-m", "marl_edit.cli", *(a.format(dir=folder) for a in args)]
        print(f"{name}: {' '.join(argv[3:])}", flush=True)
        subprocess.run([*argv, "--json"], check=True, env=env, stdout=subprocess.DEVNULL)


def _strip(x, drop: set[str]):
    if isinstance(x, dict):
        return {k: _strip(v, drop) for k, v in x.items() if k not in drop}
    if isinstance(x, list):
        return [_strip(v, drop) for v in x]
    return x


def _diff(a, b, path: str, out: list[str]) -> None:
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if k not in a or k not in b:
                out.append(f"{path}/{k}: only in {'B' if k not in a else 'A'}")
            else:
                _diff(a[k], b[k], f"{path}/{k}", out)
    elif isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        for i, (u, v) in enumerate(zip(a, b, strict=True)):
            _diff(u, v, f"{path}[{i}]", out)
    elif a != b:
        out.append(f"{path}: {str(a)[:80]!r} != {str(b)[:80]!r}")


def _tensor_diff(fa: Path, fb: Path) -> list[str]:
    """Tensors and metadata of two safetensors files (their bytes are not comparable: the
    writer orders the metadata at random)."""
    import torch
    from safetensors import safe_open

    out = []
    with safe_open(str(fa), "pt") as a, safe_open(str(fb), "pt") as b:
        if a.metadata() != b.metadata():
            out.append(f"metadata {a.metadata()} != {b.metadata()}")
        if set(a.keys()) != set(b.keys()):
            out.append(f"tensors {sorted(set(a.keys()) ^ set(b.keys()))} in one file only")
        for k in sorted(set(a.keys()) & set(b.keys())):
            if not torch.equal(a.get_tensor(k), b.get_tensor(k)):
                out.append(f"tensor {k} differs")
    return out


def compared_files(folder: Path) -> list[Path]:
    """The files compared, relative to ``folder``."""
    rel = [Path("stress/report.json"), Path("eval/table.json"), Path("cotrain/report.json")]
    suite = folder / "stress" / "suite"
    for scn in sorted(suite.iterdir()) if suite.is_dir() else []:
        for f in ("scenario.json", "edit_log.json", "final.scn.safetensors"):
            rel.append(scn.relative_to(folder) / f)
    return rel


def compare(a: Path, b: Path) -> list[str]:
    diffs: list[str] = []
    files_a, files_b = compared_files(a), compared_files(b)
    if files_a != files_b:
        diffs.append(f"file lists differ: {sorted(set(files_a) ^ set(files_b))[:10]}")
    for rel in files_a:
        fa, fb = a / rel, b / rel
        if not (fa.is_file() and fb.is_file()):
            diffs.append(f"{rel}: missing in {'A' if not fa.is_file() else 'B'}")
            continue
        if rel.suffix != ".json":
            diffs += [f"{rel}: {d}" for d in _tensor_diff(fa, fb)]
            continue
        ja = _strip(json.loads(fa.read_text().replace(str(a.resolve()), "{DIR}")), TIMING)
        jb = _strip(json.loads(fb.read_text().replace(str(b.resolve()), "{DIR}")), TIMING)
        for k in HEADER:
            ja.pop(k, None), jb.pop(k, None)
        if rel.name == "scenario.json":  # the recording path names the run's folder
            ja.pop("recording", None), jb.pop("recording", None)
        _diff(ja, jb, str(rel), diffs)
    return diffs


def main(argv: list[str]) -> int:
    if len(argv) == 2 and argv[0] == "record":
        record(Path(argv[1]).resolve())
        return 0
    if len(argv) == 3 and argv[0] == "compare":
        a, b = Path(argv[1]), Path(argv[2])
        diffs = compare(a, b)
        n = len(compared_files(a))
        for d in diffs[:50]:
            print(d)
        print(f"{n} files compared, {len(diffs)} differences")
        return 1 if diffs else 0
    print(__doc__, file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
