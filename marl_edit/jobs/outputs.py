"""Output folders a job owns: it writes only into a folder that is new, empty, or holds its own
manifest, checks that before any work, and never writes a file over its own input.

A job claims its folder with :func:`claimed` (a context manager) before it starts work:

- a folder that does not exist is made, and a manifest ``.marl-edit.json`` (format
  ``marl-edit-output``, the job's name, when it was made) is written into it;
- an empty folder gets the manifest;
- a folder holding the manifest of the same job is the job's own (it resumes there, or refuses
  what it would overwrite by its own rules, e.g. a stress report already written);
- a folder holding anything else (a user's ``report.md``, another job's output, an unreadable
  manifest) is refused with one line naming the folder and a few of the entries; nothing is
  written. An output of this job made before manifests existed is adopted only when it holds the
  job's own key file (``legacy``, e.g. a training checkpoint) and nothing but the job's outputs.

A run that fails (an error, a Ctrl-C) before it wrote anything leaves nothing behind that blocks
the next one: :func:`claimed` removes what it made when the folder holds nothing but its
manifest and empty folders (a folder it did not make is left as it was found: empty).

Single output files (a PNG drawn from a recording, a prototypes file) go through
:func:`output_file`: never one of the job's inputs, and never over an existing file that the job
cannot recognise as its own output.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import fnmatch
import json
import os
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

from marl_edit.errors import short_repr
from marl_edit.jobs.checks import OutputPathError, writable

MANIFEST = ".marl-edit.json"
"""The manifest file of an output folder."""
FORMAT = "marl-edit-output"
VERSION = 1
_SHOWN = 4
"""Entries named when a folder is refused."""


@dataclasses.dataclass(frozen=True)
class Output:
    """A claimed output folder."""

    path: Path
    job: str
    made: bool
    """This run created the folder (it did not exist)."""
    fresh: bool
    """This run wrote the manifest (the folder was new or empty): nothing of an earlier run is
    in it."""


def _entries(path: Path) -> list[str]:
    return sorted(p.name for p in path.iterdir())


def _named(names: list[str]) -> str:
    shown = ", ".join(names[:_SHOWN])
    return shown + (f" and {len(names) - _SHOWN} more" if len(names) > _SHOWN else "")


def read_manifest(path: Path, name: str = "out") -> dict | None:
    """The manifest of output folder ``path``; None when it has none. OutputPathError naming the
    file when it is not a manifest of this format."""
    file = path / MANIFEST
    if not file.exists():
        return None
    try:
        data = json.loads(file.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise OutputPathError(
            f"{name}: {file} is not a marl-edit output manifest ({type(e).__name__}); "
            "give a new folder (nothing is overwritten)"
        ) from None
    if (
        not isinstance(data, dict)
        or data.get("format") != FORMAT
        or not isinstance(data.get("job"), str)
    ):
        raise OutputPathError(
            f"{name}: {file} is not a marl-edit output manifest (format "
            f"{short_repr(data.get('format') if isinstance(data, dict) else data)}); "
            "give a new folder (nothing is overwritten)"
        )
    if data.get("version") != VERSION:
        raise OutputPathError(
            f"{name}: {file}: version {short_repr(data.get('version'))} of the manifest, this "
            f"marl-edit reads version {VERSION}; give a new folder"
        )
    return data


def _write_manifest(path: Path, job: str) -> None:
    from marl_edit.files import atomic_text

    made = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    body = {"format": FORMAT, "version": VERSION, "job": job, "made": made}
    atomic_text(path / MANIFEST, json.dumps(body, indent=1) + "\n")


def claim(
    name: str,
    path: str | os.PathLike,
    job: str,
    *,
    legacy: Callable[[Path], bool] | None = None,
) -> Output:
    """Claim folder ``path`` (option ``name``) for job ``job`` (module docstring); raises
    OutputPathError naming the option, the folder and what is in it when it is not the job's.
    ``legacy(path)`` says whether a folder without a manifest is this job's output of an earlier
    version (then the manifest is added)."""
    path = writable(name, path, folder=True)
    if not path.exists():
        try:
            path.mkdir(parents=True)
        except OSError as e:
            raise OutputPathError(f"{name}: cannot create {path} ({e.strerror})") from None
        _write_manifest(path, job)
        return Output(path, job, made=True, fresh=True)
    manifest = read_manifest(path, name)
    if manifest is not None:
        if manifest["job"] != job:
            raise OutputPathError(
                f"{name}: {path} holds the output of `marl-edit {manifest['job']}`, not of "
                f"`marl-edit {job}`; give a new folder (nothing is overwritten)"
            )
        return Output(path, job, made=False, fresh=False)
    names = _entries(path)
    if names:
        if legacy is not None and legacy(path):
            _write_manifest(path, job)
            return Output(path, job, made=False, fresh=False)
        raise OutputPathError(
            f"{name}: {path} holds files marl-edit did not make there ({_named(names)}); give a "
            "new or empty folder (nothing is overwritten)"
        )
    _write_manifest(path, job)
    return Output(path, job, made=False, fresh=True)


def _only_scaffolding(path: Path, top: bool = True) -> bool:
    """Whether ``path`` holds nothing but its manifest (``top``) and (recursively) empty
    folders."""
    for p in path.iterdir():
        if p.is_dir() and not p.is_symlink():
            if not _only_scaffolding(p, top=False):
                return False
        elif not (top and p.name == MANIFEST):
            return False
    return True


def _empty_dirs(path: Path) -> None:
    for p in path.iterdir():
        if p.is_dir() and not p.is_symlink():
            _empty_dirs(p)
            p.rmdir()


def release(out: Output) -> bool:
    """After a failed run: remove what the claim made when nothing else was written (the
    manifest, empty folders; the folder itself when the claim made it). Returns whether it did.
    A folder of an earlier run (not ``fresh``) is never touched."""
    if not out.fresh or not out.path.is_dir():
        return False
    try:
        if not _only_scaffolding(out.path):
            return False
        _empty_dirs(out.path)
        (out.path / MANIFEST).unlink(missing_ok=True)
        if out.made:
            out.path.rmdir()
    except OSError:
        return False
    return True


@contextlib.contextmanager
def claimed(
    name: str,
    path: str | os.PathLike,
    job: str,
    *,
    legacy: Callable[[Path], bool] | None = None,
) -> Iterator[Output]:
    """:func:`claim` for the body of a job; on any failure (Ctrl-C included) the claim is
    :func:`release`-d when the run wrote nothing, then the failure propagates."""
    out = claim(name, path, job, legacy=legacy)
    try:
        yield out
    except BaseException:
        release(out)
        raise


def legacy_holding(key: str, allowed: Iterable[str]) -> Callable[[Path], bool]:
    """A ``legacy`` test: the folder holds an entry matching ``key`` and nothing outside
    ``allowed`` (names or ``fnmatch`` patterns)."""
    allowed = (key, *allowed)

    def test(path: Path) -> bool:
        names = _entries(path)
        ok = all(any(fnmatch.fnmatchcase(n, a) for a in allowed) for n in names)
        return ok and any(fnmatch.fnmatchcase(n, key) for n in names)

    return test


def output_file(
    name: str,
    path: str | os.PathLike,
    inputs: Iterable[str | os.PathLike] = (),
    *,
    ours: Callable[[Path], bool] | None = None,
) -> Path:
    """Check output file ``path`` (option ``name``) before any work: not one of ``inputs``
    (the same file, by any path), and not an existing file unless ``ours(path)`` recognises it
    as this job's own output. Returns the path (``~`` expanded)."""
    path = writable(name, path)
    for given in inputs:
        given = Path(given).expanduser()
        if given.exists() and path.exists() and os.path.samefile(given, path):
            raise OutputPathError(
                f"{name}: {path} is the input {given}; give another file (an input is never "
                "overwritten)"
            )
        if given.resolve() == path.resolve():
            raise OutputPathError(
                f"{name}: {path} is the input {given}; give another file (an input is never "
                "overwritten)"
            )
    if path.exists() and not (ours is not None and ours(path)):
        raise OutputPathError(
            f"{name}: {path} exists and marl-edit did not make it; give a new file (nothing is "
            "overwritten)"
        )
    return path


def inside(path: str | os.PathLike, folder: str | os.PathLike) -> bool:
    """Whether ``path`` is ``folder`` or lies in it (resolved: symlinks and ``..`` followed)."""
    path, folder = Path(path).expanduser().resolve(), Path(folder).expanduser().resolve()
    return path == folder or folder in path.parents


@contextlib.contextmanager
def claimed_with(
    name: str,
    path: str | os.PathLike,
    job: str,
    *,
    record_dir: str | os.PathLike | None = None,
    legacy: Callable[[Path], bool] | None = None,
) -> Iterator[Output]:
    """:func:`claimed` for ``path`` and, when it lies outside it, the job's recording folder
    ``record_dir`` (option ``recording.dir``): both released on failure."""
    with contextlib.ExitStack() as stack:
        out = stack.enter_context(claimed(name, path, job, legacy=legacy))
        if record_dir is not None and not inside(record_dir, out.path):
            stack.enter_context(claimed("recording.dir", record_dir, job))
        yield out
