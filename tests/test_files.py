"""Atomic writes and file headers."""

import os

import pytest

from marl_edit.errors import MarlEditError
from marl_edit.files import (
    FileFormatError,
    atomic_text,
    atomic_with,
    atomic_write,
    check_header,
    fresh_dir,
    load_torch,
)


def test_atomic_write_replaces_only_on_success(tmp_path):
    path = tmp_path / "sub" / "f.txt"
    atomic_text(path, "one")
    assert path.read_text() == "one"
    with pytest.raises(RuntimeError), atomic_write(path, "w") as f:
        f.write("half")
        raise RuntimeError("interrupted")
    assert path.read_text() == "one"
    assert sorted(p.name for p in path.parent.iterdir()) == ["f.txt"]  # no temp file left
    assert (path.stat().st_mode & 0o777) == (0o666 & ~_umask())


def _umask():
    mask = os.umask(0)
    os.umask(mask)
    return mask


def test_atomic_with_a_name_only_writer(tmp_path):
    path = tmp_path / "g.bin"
    atomic_with(path, lambda name: open(name, "wb").write(b"abc"))
    assert path.read_bytes() == b"abc"

    def full(name):
        open(name, "wb").write(b"ab")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        atomic_with(path, full)
    assert path.read_bytes() == b"abc" and len(list(tmp_path.iterdir())) == 1


def test_fresh_dir_is_new_and_beside(tmp_path):
    a, b = fresh_dir(tmp_path / "out"), fresh_dir(tmp_path / "out")
    assert a != b and a.parent == tmp_path and not any(a.iterdir())


def test_check_header_names_file_and_field():
    check_header({"format": "x", "version": 2}, "x", (1, 2), "f.json")
    with pytest.raises(FileFormatError, match=r"f.json: field 'format' is 'y', expected 'x'"):
        check_header({"format": "y", "version": 1}, "x", 1, "f.json")
    with pytest.raises(FileFormatError, match=r"f.json: field 'version' is 3, expected 1"):
        check_header({"format": "x", "version": 3}, "x", 1, "f.json")
    with pytest.raises(FileFormatError, match="top level must be a mapping, got list"):
        check_header([], "x", 1, "f.json")
    assert issubclass(FileFormatError, MarlEditError)


def test_load_torch_names_the_file(tmp_path):
    with pytest.raises(FileFormatError, match="no such model file"):
        load_torch(tmp_path / "none.pt", "model")
    (tmp_path / "bad.pt").write_bytes(b"not a torch file")
    with pytest.raises(FileFormatError, match=r"bad.pt: not a readable model file"):
        load_torch(tmp_path / "bad.pt", "model")
