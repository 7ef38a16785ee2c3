"""``marl-edit view``, ``recordings summarize``, ``recordings png`` through the generic CLI."""

import json
import os

from marl_edit.cli import main


def _err_line(capsys) -> str:
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1, lines
    return lines[0]


def test_summarize_reads_the_table_back(folder, episodes, capsys):
    assert main(["recordings", "summarize", str(folder), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    rows = s["recordings"]
    assert [r["episode"] for r in rows] == [0, 1]
    assert [r["outcome"] for r in rows][0] == "safe" and rows[1]["collided"] is True
    n = len(episodes[0].records)
    assert [r["edits"] for r in rows] == [n, n]
    accepted = sum(r.accepted for r in episodes[0].records)
    assert s["totals"] == {
        "recordings": 2,
        "edits": 2 * n,
        "accepted": 2 * accepted,
        "collisions": 1,
        "at_fault": int(rows[1]["at_fault"]),
    }
    assert main(["recordings", "summarize", str(folder)]) == 0
    text = capsys.readouterr().out
    head, *body = text.strip().splitlines()
    assert head.split() == [
        "file",
        "scenario",
        "episode",
        "outcome",
        "edits",
        "accepted",
        "collisions",
    ]
    assert len(body) == 3 and body[-1].startswith("total") and rows[0]["file"] in body[0]


def test_png_is_a_real_image(folder, tmp_path, capsys):
    (rrd, *_) = sorted(folder.glob("*.rrd"))
    out = tmp_path / "view" / "bird.png"
    assert main(["recordings", "png", str(rrd), "--out", str(out)]) == 0
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
    assert str(out) in capsys.readouterr().out


def test_png_never_over_its_input_nor_a_picture_it_did_not_draw(folder, tmp_path, capsys):
    (rrd, *_) = sorted(folder.glob("*.rrd"))
    given = tmp_path / "good.rrd"
    given.write_bytes(rrd.read_bytes())
    before = given.read_bytes()
    assert main(["recordings", "png", str(given), "--out", str(given)]) == 2
    assert "is the input" in _err_line(capsys) and given.read_bytes() == before
    mine = tmp_path / "mine.png"
    mine.write_bytes(b"\x89PNG\r\n\x1a\nmy own picture")
    assert main(["recordings", "png", str(given), "--out", str(mine)]) == 2
    assert "did not make" in _err_line(capsys)
    assert mine.read_bytes() == b"\x89PNG\r\n\x1a\nmy own picture"
    drawn = tmp_path / "drawn.png"
    assert main(["recordings", "png", str(given), "--out", str(drawn)]) == 0
    assert main(["recordings", "png", str(given), "--out", str(drawn)]) == 0  # its own: redrawn
    assert main(["recordings", "png", str(given)]) == 0  # good.png beside the input
    assert (tmp_path / "good.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert given.read_bytes() == before


def test_view_dry_run_names_the_newest_file(folder, capsys):
    files = sorted(folder.glob("*.rrd"))
    for i, f in enumerate(files):  # make the first one the newest
        os.utime(f, ns=(10**18 - i, 10**18 - i))
    assert main(["view", str(folder), "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert str(files[0]) in out and "rerun" in out and str(files[1]) not in out
    assert main(["view", str(files[1]), "--dry-run", "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert (
        s["file"] == str(files[1]) and s["spawned"] is False and s["command"][-1] == str(files[1])
    )


def test_bad_paths_are_one_line_naming_them(tmp_path, capsys):
    missing = tmp_path / "nowhere.rrd"
    empty = tmp_path / "empty"
    empty.mkdir()
    bad = tmp_path / "corrupt.rrd"
    bad.write_bytes(b"\x00garbage" * 100)
    text = tmp_path / "notes.rrd"
    text.write_text("hello\n")
    cases = [
        (["view", str(missing), "--dry-run"], str(missing)),
        (["view", str(empty), "--dry-run"], str(empty)),
        (["recordings", "summarize", str(missing)], str(missing)),
        (["recordings", "summarize", str(empty)], str(empty)),
        (["recordings", "png", str(missing)], str(missing)),
        (["recordings", "png", str(bad)], str(bad)),
        (["recordings", "png", str(text)], str(text)),
        (["recordings", "summarize", str(bad)], str(bad)),
    ]
    for argv, name in cases:
        assert main(argv) == 2, argv
        assert name in _err_line(capsys), argv
