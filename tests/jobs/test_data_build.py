"""`data build` through the generic CLI: the highway source end to end, --path semantics."""

import json

from marl_edit.cli import main, parse_flags
from marl_edit.jobs import data_build


def test_highway_build_then_cache_hit(tmp_path, capsys):
    out = tmp_path / "ds"
    argv = ["data", "build", "--source", "highway", "--n", "2", "--seed", "3", "--workers", "1"]
    argv += ["--out", str(out), "window.max_agents=8", "--json", "--quiet"]
    assert main(argv) == 0
    first = json.loads(capsys.readouterr().out)
    assert first["path"] == str(out) and first["split"] == "train" and not first["cache_hit"]
    assert first["windows"] >= 2
    assert main(argv) == 0
    assert json.loads(capsys.readouterr().out)["cache_hit"]
    assert main(argv[:-2]) == 0  # text form
    assert capsys.readouterr().out.startswith("cache hit (nothing changed):")


def test_path_flag_is_repeatable_and_replaces_the_files_list():
    base = data_build.Config(paths=("from-file",))
    cfg = parse_flags("data build", data_build.Config, base, ["--path", "a", "--path", "b"])
    assert cfg.paths == ("a", "b")
    assert parse_flags("data build", data_build.Config, base, []).paths == ("from-file",)
    cfg = parse_flags("data build", data_build.Config, base, ["--split", "heldout"])
    assert cfg.split is data_build.Split.HELDOUT and cfg.paths == ("from-file",)
