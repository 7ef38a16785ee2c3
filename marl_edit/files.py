"""File helpers shared by every module that writes or reads a project file.

- :func:`atomic_write` / :func:`atomic_torch_save` / :func:`atomic_text`: write to a temporary
  file in the destination folder, then ``os.replace`` it onto the destination, so a reader never
  sees half a file and an interrupted job never destroys the previous version.
- :func:`fresh_dir`: a new, uniquely named temporary folder beside a destination (for jobs that
  build a folder and swap it in).
- :func:`check_header`: the ``format`` / ``version`` header every versioned project file carries,
  checked with errors that name the file and field.
- :func:`load_torch`: ``torch.load(weights_only=True)`` with errors that name the file; a NaN
  or inf in any tensor of the file is refused, naming its key.
- :func:`check_state_dict`: a state dict read from a file fits its model (keys, shapes, kinds),
  the first bad key named.
"""

from __future__ import annotations

import contextlib
import os
import pickle
import tempfile
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import IO

from marl_edit.errors import MarlEditError


class FileFormatError(MarlEditError):
    """A project file is missing, unreadable or has the wrong header; names file and field."""


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def _temp_beside(path: Path) -> Iterator[str]:
    """A temporary file name beside ``path``; on success the file replaces ``path``, on any
    exception it is removed and ``path`` is left as it was. Parent folders are created. The file
    gets the usual mode (0666 & ~umask), not ``mkstemp``'s 0600."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        yield tmp
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.remove(tmp)
        raise


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike, mode: str = "wb") -> Iterator[IO]:
    """Open a temporary file beside ``path`` for writing; on success it replaces ``path``.

    On any exception the temporary file is removed and ``path`` is left as it was.
    """
    with _temp_beside(Path(path)) as tmp, open(tmp, mode) as f:
        yield f
        f.flush()
        os.fsync(f.fileno())


def atomic_torch_save(obj, path: str | os.PathLike) -> Path:
    """``torch.save(obj)`` to ``path`` atomically. Returns the path."""
    import torch

    with atomic_write(path, "wb") as f:
        torch.save(obj, f)
    return Path(path)


def atomic_text(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically. Returns the path."""
    with atomic_write(path, "w") as f:
        f.write(text)
    return Path(path)


def atomic_with(path: str | os.PathLike, write: Callable[[str], None]) -> Path:
    """Atomic write through a writer that only takes a file name (e.g. ``safetensors``).

    ``write(tmp_name)`` must create the file ``tmp_name``; it then replaces ``path``.
    """
    with _temp_beside(Path(path)) as tmp:
        write(tmp)
    return Path(path)


def safetensors_bytes(tensors: dict, metadata: dict[str, str] | None = None) -> bytes:
    """A safetensors file's bytes with its JSON header's keys sorted: safetensors' own writer
    orders the metadata at random (a hash map), so identical tensors and metadata gave
    different files run to run. The header is re-serialised with sorted keys and padded with
    spaces to a multiple of 8 bytes, as the format asks; the data section is unchanged (its
    offsets are relative to it), and any safetensors reader reads the result."""
    import json

    from safetensors.torch import save

    raw = save(tensors, metadata=metadata)
    n = int.from_bytes(raw[:8], "little")
    header = json.loads(raw[8 : 8 + n])
    text = json.dumps(header, sort_keys=True, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 8)
    return len(text).to_bytes(8, "little") + text + raw[8 + n :]


def atomic_safetensors(path: str | os.PathLike, tensors: dict, metadata=None) -> Path:
    """:func:`safetensors_bytes` written atomically (temp file + rename) to ``path``."""
    data = safetensors_bytes(tensors, metadata)
    return atomic_with(path, lambda tmp: Path(tmp).write_bytes(data))


def fresh_dir(dest: str | os.PathLike) -> Path:
    """A new, empty, uniquely named folder beside ``dest`` (same file system, so a later
    ``os.replace`` onto ``dest`` is atomic). Never a fixed sibling name."""
    dest = Path(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    return Path(tempfile.mkdtemp(prefix=f".{dest.name}.", suffix=".tmp", dir=dest.parent))


def check_header(
    data,
    fmt: str,
    version: int | str | Iterable[int | str],
    where: str | os.PathLike,
    error: type[Exception] = FileFormatError,
) -> None:
    """Check that ``data`` is a mapping whose ``format`` is ``fmt`` and ``version`` is one of
    ``version``. Raises ``error`` naming ``where`` (a file name) and the field."""
    if not isinstance(data, dict):
        raise error(f"{where}: top level must be a mapping, got {type(data).__name__}")
    if data.get("format") != fmt:
        raise error(f"{where}: field 'format' is {data.get('format')!r}, expected {fmt!r}")
    versions = (version,) if isinstance(version, int | str) else tuple(version)
    if data.get("version") not in versions:
        want = versions[0] if len(versions) == 1 else list(versions)
        raise error(f"{where}: field 'version' is {data.get('version')!r}, expected {want!r}")


def load_torch(path: str | os.PathLike, what: str, error: type[Exception] = FileFormatError):
    """``torch.load(path, weights_only=True)`` on the CPU; a missing or corrupt file raises
    ``error`` naming the file and ``what`` it should have been."""
    import torch

    path = Path(path)
    if not path.is_file():
        raise error(f"{path}: no such {what} file")
    try:
        data = torch.load(path, weights_only=True, map_location="cpu")
    except Exception as e:  # noqa: BLE001 - torch raises many types for corrupt files
        why = str(e).split(". ")[0].splitlines()[0] if str(e) else ""  # torch's first sentence
        if isinstance(e, pickle.UnpicklingError):
            why = "not a torch file of plain tensors and containers (loaded with weights_only=True)"
        raise error(f"{path}: not a readable {what} file ({type(e).__name__}: {why})") from None
    for key, t in _tensors(data):  # no project file holds a NaN or an inf tensor entry
        if (t.is_floating_point() or t.is_complex()) and not bool(torch.isfinite(t).all()):
            raise error(f"{path}: field '{key}' is not a finite tensor (NaN or inf)")
    return data


def _tensors(data, key: str = "", depth: int = 0) -> Iterator[tuple[str, object]]:
    """(dotted key, tensor) of every tensor in nested dicts / lists / tuples ``data``."""
    import torch

    if torch.is_tensor(data):
        yield key or "<top level>", data
    elif depth < 64 and isinstance(data, dict | list | tuple):
        items = data.items() if isinstance(data, dict) else enumerate(data)
        for k, v in items:
            yield from _tensors(v, f"{key}.{k}" if key else str(k), depth + 1)


def check_finite_tensors(
    mapping, where: str | os.PathLike, field: str, error: type[Exception] = FileFormatError
) -> None:
    """Every value of ``mapping`` (a state dict) is a finite tensor; raises ``error`` naming
    ``where`` (a file) and ``field.<key>``."""
    import torch

    if not isinstance(mapping, dict):
        raise error(f"{where}: field '{field}' is a {type(mapping).__name__}, expected a mapping")
    for k, v in mapping.items():
        if not torch.is_tensor(v) or (v.is_floating_point() and not bool(torch.isfinite(v).all())):
            raise error(f"{where}: field '{field}.{k}' is not a finite tensor")


def check_state_dict(
    state, expected, where: str | os.PathLike, field: str, error: type[Exception] = FileFormatError
) -> None:
    """``state`` (a state dict read from file ``where``) fits ``expected`` (the state dict of the
    module it is for; a module on the ``meta`` device will do): the same keys, each a tensor of
    the same shape and kind (floating, integer or bool), finite. Raises ``error`` naming
    ``where`` and the first bad ``field.<key>`` (``load_state_dict``'s own errors list every key
    on many lines, or cast an integer tensor into a float parameter without a word)."""
    import torch

    def kind(t) -> str:
        return "bool" if t.dtype == torch.bool else "float" if t.is_floating_point() else "int"

    if not isinstance(state, dict):
        raise error(f"{where}: field '{field}' is a {type(state).__name__}, expected a mapping")
    for k, ref in expected.items():
        v = state.get(k)
        misfit = f"{where}: field '{field}' does not fit: key '{k}'"
        if k not in state:
            raise error(f"{misfit} is missing")
        if not torch.is_tensor(v):
            raise error(f"{misfit} is a {type(v).__name__}, expected a tensor")
        if tuple(v.shape) != tuple(ref.shape):
            raise error(f"{misfit} has shape {tuple(v.shape)}, expected {tuple(ref.shape)}")
        if kind(v) != kind(ref):
            raise error(f"{misfit} has dtype {v.dtype}, expected {ref.dtype}")
        if v.is_floating_point() and not bool(torch.isfinite(v).all()):
            raise error(f"{where}: field '{field}.{k}' is not a finite tensor (NaN or inf)")
    extra = sorted(str(k) for k in state if k not in expected)
    if extra:
        raise error(f"{where}: field '{field}' does not fit: key '{extra[0]}' is unknown")
