"""Write (or check) the SHA-256 list of the NGSIM held-out files shipped with the package.

The train-split guard of :mod:`marl_edit.sources.dataset` refuses any source whose content hash
is in ``marl_edit/assets/heldout_sha256.json``, so a held-out file copied or renamed outside its
``heldout/`` folder still cannot enter a training set. This script is the reproducible command
that writes that file: the SHA-256 (the same hash the dataset manifest records) of every regular
file under ``<data>/heldout``, keyed by its path relative to that folder, sorted, with the
file's ``format``/``version`` header. It only hashes bytes; nothing is fitted on held-out data.

    python tools/heldout_hashes.py                 # write marl_edit/assets/heldout_sha256.json
    python tools/heldout_hashes.py --check         # exit 1 if the shipped list is out of date
    python tools/heldout_hashes.py --data PATH     # the commonroad-ngsim folder (default:
                                                   # $MARL_EDIT_DATA or ../shared/data/...)
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from marl_edit.files import atomic_text
from marl_edit.sources.commonroad import default_data_dir
from marl_edit.sources.dataset import (
    HELDOUT_HASHES,
    HELDOUT_HASHES_FORMAT,
    HELDOUT_HASHES_VERSION,
    sha256_file,
)


def hash_table(heldout: Path) -> dict:
    """The JSON document for the files under ``heldout`` (a folder)."""
    files = sorted(
        (p for p in heldout.rglob("*") if p.is_file()), key=lambda p: p.relative_to(heldout)
    )
    if not files:
        raise SystemExit(f"{heldout}: no files to hash")
    return {
        "format": HELDOUT_HASHES_FORMAT,
        "version": HELDOUT_HASHES_VERSION,
        "about": "SHA-256 of every file in commonroad-ngsim/heldout; refused by train builds",
        "command": "python tools/heldout_hashes.py",
        "files": {p.relative_to(heldout).as_posix(): sha256_file(p) for p in files},
    }


def render(table: dict) -> str:
    return json.dumps(table, indent=1, sort_keys=True) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, help="the commonroad-ngsim folder (holding heldout/)")
    ap.add_argument("--out", type=Path, default=HELDOUT_HASHES, help="file to write or check")
    ap.add_argument("--check", action="store_true", help="compare with --out, write nothing")
    args = ap.parse_args(argv)
    data = args.data or default_data_dir()
    if data is None or not (data / "heldout").is_dir():
        print(
            f"no heldout/ folder under {data}; pass --data or set MARL_EDIT_DATA", file=sys.stderr
        )
        return 2
    text = render(hash_table(data / "heldout"))
    if args.check:
        current = args.out.read_text() if args.out.is_file() else ""
        if current != text:
            print(f"{args.out}: out of date; run python tools/heldout_hashes.py", file=sys.stderr)
            return 1
        print(f"{args.out}: up to date ({len(json.loads(text)['files'])} files)")
        return 0
    atomic_text(args.out, text)
    print(f"wrote {args.out} ({len(json.loads(text)['files'])} files)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
