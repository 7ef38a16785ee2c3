"""Output folders (``marl_edit.jobs.outputs``): a job writes only into a folder that is new,
empty or holds its own manifest, checked before any work; a failed run leaves nothing behind
that blocks the next one; a file is never written over the job's input.

The job cases are the ones a probe found overwriting a user's files: ``stress --out`` over a
folder holding an unrelated ``report.md``, ``summary.png``, ``worst.png`` and a ``.rrd``;
``cotrain output=`` over a user's ``report.md`` and ``editor.pt``; an empty ``suite/`` left by
a failed run that then refused the folder."""

import json
import os
from pathlib import Path

import pytest

from marl_edit.cli import main
from marl_edit.jobs import outputs
from marl_edit.jobs.checks import OutputPathError

PLUGINS = Path(__file__).resolve().parents[1] / "planners" / "plugins"
ROOT = Path(__file__).resolve().parents[2]

pytestmark = pytest.mark.usefixtures("one_thread")  # tests/jobs/conftest.py


def user_files(folder: Path) -> dict[str, bytes]:
    """A user's unrelated files, in ``folder``; returns name -> bytes."""
    folder.mkdir(parents=True, exist_ok=True)
    files = {
        "report.md": b"# my notes\n",
        "summary.png": b"\x89PNG\r\n\x1a\nmine",
        "worst.png": b"\x89PNG\r\n\x1a\nalso mine",
        "editor.pt": b"my weights",
        "drive.rrd": b"my recording",
    }
    for name, data in files.items():
        (folder / name).write_bytes(data)
    return files


def unchanged(folder: Path, files: dict[str, bytes]) -> bool:
    return sorted(p.name for p in folder.iterdir()) == sorted(files) and all(
        (folder / n).read_bytes() == b for n, b in files.items()
    )


# ----------------------------------------------------------------------------- the rules
def test_a_new_folder_is_made_with_its_manifest(tmp_path):
    out = outputs.claim("out", tmp_path / "a" / "b", "stress")
    assert out.made and out.fresh and out.path.is_dir()
    m = json.loads((out.path / outputs.MANIFEST).read_text())
    assert m["format"] == outputs.FORMAT and m["job"] == "stress" and m["version"] == 1


def test_an_empty_folder_is_claimed_and_released_empty(tmp_path):
    out = outputs.claim("out", tmp_path, "stress")
    assert not out.made and out.fresh
    (tmp_path / "suite" / "deep").mkdir(parents=True)  # scaffolding only
    assert outputs.release(out)
    assert tmp_path.is_dir() and not any(tmp_path.iterdir())


def test_the_jobs_own_folder_is_reclaimed_by_it_and_refused_by_another(tmp_path):
    outputs.claim("out", tmp_path, "eval")
    (tmp_path / "table.json").write_text("{}")
    again = outputs.claim("out", tmp_path, "eval")
    assert not again.fresh
    assert not outputs.release(again)  # an earlier run's folder is never touched
    assert (tmp_path / "table.json").exists()
    with pytest.raises(
        OutputPathError, match=r"output of `marl-edit eval`, not of `marl-edit stress`"
    ):
        outputs.claim("out", tmp_path, "stress")


def test_a_folder_of_someone_elses_files_is_refused_naming_them(tmp_path):
    files = user_files(tmp_path)
    with pytest.raises(OutputPathError) as e:
        outputs.claim("out", tmp_path, "stress")
    msg = str(e.value)
    assert str(tmp_path) in msg and "did not make" in msg and "drive.rrd" in msg
    assert "and 1 more" in msg and "\n" not in msg
    assert unchanged(tmp_path, files)


@pytest.mark.parametrize(
    "text",
    [
        "",
        "not json",
        "[1, 2]",
        '{"format": "other", "job": "stress", "version": 1}',
        '{"format": "marl-edit-output", "job": "stress", "version": 99}',
    ],
)
def test_a_bad_manifest_is_named_not_trusted(tmp_path, text):
    (tmp_path / outputs.MANIFEST).write_text(text)
    with pytest.raises(OutputPathError, match=outputs.MANIFEST):
        outputs.claim("out", tmp_path, "stress")


@pytest.mark.parametrize("name", ["x.json", outputs.MANIFEST])
def test_a_run_that_wrote_something_keeps_it(tmp_path, name):
    out = outputs.claim("out", tmp_path / "new", "stress")
    (out.path / "suite").mkdir()
    (out.path / "suite" / name).write_text("{}")  # a manifest's name deeper down is a file too
    assert not outputs.release(out)
    assert (out.path / "suite" / name).exists() and (out.path / outputs.MANIFEST).exists()


def test_a_failure_inside_claimed_removes_the_new_folder(tmp_path):
    target = tmp_path / "new"
    with pytest.raises(KeyboardInterrupt), outputs.claimed("out", target, "stress") as out:
        (out.path / "suite").mkdir()
        raise KeyboardInterrupt
    assert not target.exists()


def test_an_older_output_of_the_job_is_adopted_only_with_its_key_file(tmp_path):
    legacy = outputs.legacy_holding("cells", ("table.json", "*.png"))
    (tmp_path / "cells").mkdir()
    (tmp_path / "bars.png").write_bytes(b"")
    assert not outputs.claim("out", tmp_path, "eval", legacy=legacy).fresh
    other = tmp_path / "other"
    other.mkdir()
    (other / "table.json").write_text("{}")  # no cells/: not an eval folder
    with pytest.raises(OutputPathError, match="did not make"):
        outputs.claim("out", other, "eval", legacy=legacy)
    (other / "cells").mkdir()
    (other / "notes.txt").write_text("mine")  # a file no eval makes
    with pytest.raises(OutputPathError, match="did not make"):
        outputs.claim("out", other, "eval", legacy=legacy)


def test_an_output_file_is_never_an_input_nor_a_stranger(tmp_path):
    given = tmp_path / "good.rrd"
    given.write_bytes(b"input")
    with pytest.raises(OutputPathError, match="is the input"):
        outputs.output_file("out", given, [given])
    link = tmp_path / "link.rrd"
    os.symlink(given, link)
    with pytest.raises(OutputPathError, match="is the input"):
        outputs.output_file("out", link, [given])
    with pytest.raises(OutputPathError, match="is the input"):
        outputs.output_file("out", tmp_path / "x" / ".." / "good.rrd", [given])
    other = tmp_path / "other.png"
    other.write_bytes(b"mine")
    with pytest.raises(OutputPathError, match="did not make it"):
        outputs.output_file("out", other)
    assert outputs.output_file("out", other, ours=lambda p: True) == other
    assert outputs.output_file("out", tmp_path / "new.png", [given]) == tmp_path / "new.png"
    assert given.read_bytes() == b"input" and other.read_bytes() == b"mine"


# ----------------------------------------------------------------------------- the jobs
@pytest.mark.parametrize(
    "argv",
    [
        ["stress", "--out", "{d}", "--episodes", "2"],
        ["generate", "--out", "{d}", "--n", "2"],
        ["eval", "--config", str(ROOT / "configs/eval_ci.yaml"), "--out", "{d}"],
        ["cotrain", "--config", str(ROOT / "configs/cotrain_ci.yaml"), "--output", "{d}"],
        ["train", "--config", str(ROOT / "configs/editor_ci.yaml"), "--output", "{d}"],
        ["play", "--episodes", "1", "--record", "{d}"],
        [
            "pretrain",
            "planner-ppo",
            "--config",
            str(ROOT / "configs/planner_ppo.ci.yaml"),
            "--output",
            "{d}",
        ],
        [
            "pretrain",
            "planner-il",
            "--config",
            str(ROOT / "configs/planner_il.ci.yaml"),
            "--output",
            "{d}",
        ],
        ["pretrain", "forecast", "--output", "{d}"],
        ["pretrain", "plausibility", "--output", "{d}"],
    ],
    ids=lambda a: "-".join(x for x in a[:2] if not x.startswith("-")),
)
def test_every_job_refuses_a_folder_of_user_files_before_any_work(argv, tmp_path, capsys):
    files = user_files(tmp_path / "mine")
    code = main([a.format(d=tmp_path / "mine") for a in argv])
    err = capsys.readouterr().err
    assert code == 2, err
    assert "did not make" in err and str(tmp_path / "mine") in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1
    assert unchanged(tmp_path / "mine", files)


def test_a_stress_run_that_fails_leaves_no_folder_and_the_next_one_runs(tmp_path, capsys):
    out = tmp_path / "s"
    bad = f"{PLUGINS / 'exit_at_import.py'}:Planner"
    assert main(["stress", "--out", str(out), "--quiet", "--planner", bad, "--episodes", "2"]) == 2
    assert "exit_at_import" in capsys.readouterr().err
    assert not out.exists()  # no half-made folder, no empty suite/
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["stress", "--out", str(empty), "--quiet", "--planner", bad]) == 2
    assert not any(empty.iterdir())  # an empty folder of the user's is left empty
    argv = ["stress", "--out", str(out), "--quiet", "--json", "--episodes", "2", "--num-envs", "2"]
    assert main([*argv, "recording.mode=off"]) == 0
    assert (out / "report.json").is_file() and (out / outputs.MANIFEST).is_file()
    capsys.readouterr()
    assert main([*argv, "recording.mode=off"]) == 2  # its own finished folder: not overwritten
    assert "exists already" in capsys.readouterr().err


def test_a_recording_folder_outside_out_is_claimed_too(tmp_path, capsys):
    files = user_files(tmp_path / "rec")
    argv = ["stress", "--out", str(tmp_path / "s"), "--quiet", "--episodes", "2"]
    assert main([*argv, f"recording.dir={tmp_path / 'rec'}"]) == 2
    err = capsys.readouterr().err
    assert "recording.dir" in err and "did not make" in err
    assert unchanged(tmp_path / "rec", files) and not (tmp_path / "s").exists()
