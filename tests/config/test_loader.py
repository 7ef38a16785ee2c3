"""The YAML config loader: unknown and duplicate keys refused by name, anchors and merge keys
kept, dotted overrides checked against the dataclass."""

import dataclasses
import enum
import subprocess
import sys

import pytest

from marl_edit.config import (
    ConfigError,
    apply_overrides,
    build,
    load_config,
    parse_override,
    parse_yaml,
    to_dict,
)


class Color(enum.Enum):
    RED = "red"
    BLUE = "blue"


@dataclasses.dataclass(frozen=True)
class Inner:
    width: float = 1.0
    """Width [m]."""
    sizes: tuple[int, ...] = ()

    def __post_init__(self):
        if self.width <= 0:
            raise ValueError(f"width must be > 0, got {self.width}")


@dataclasses.dataclass(frozen=True)
class Outer:
    n: int = 1
    color: Color = Color.RED
    label: str | None = None
    a: Inner = Inner()
    b: Inner = Inner()


def _write(tmp_path, text, name="c.yaml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_duplicate_top_level_key_names_file_key_and_lines(tmp_path):
    path = _write(tmp_path, "n: 1\ncolor: red\nn: 2\n")
    with pytest.raises(ConfigError) as e:
        load_config(path, Outer)
    msg = str(e.value)
    assert "c.yaml" in msg and "duplicate key 'n' at line 3" in msg and "line 1" in msg


def test_duplicate_nested_key_is_refused(tmp_path):
    path = _write(tmp_path, "a:\n  width: 2.0\n  sizes: [1]\n  width: 3.0\n")
    with pytest.raises(ConfigError, match=r"c\.yaml: duplicate key 'width' at line 4"):
        load_config(path, Outer)


def test_duplicate_key_inside_an_anchor_is_refused():
    with pytest.raises(ConfigError, match="duplicate key 'width'"):
        parse_yaml("a: &f {width: 1.0, width: 2.0}\nb: *f\n")


def test_anchors_aliases_and_merge_keys_still_load(tmp_path):
    text = (
        "a: &inner\n  width: 2.5\n  sizes: [1, 2]\n"
        "b:\n  <<: *inner\n  width: 4.0\n"  # overriding a merged key is not a duplicate
    )
    cfg = load_config(_write(tmp_path, text), Outer)
    assert cfg.a == Inner(2.5, (1, 2)) and cfg.b == Inner(4.0, (1, 2))
    aliased = load_config(_write(tmp_path, "a: &i {width: 3.0}\nb: *i\n", "d.yaml"), Outer)
    assert aliased.a == aliased.b == Inner(3.0)
    chained = parse_yaml("x: &x {p: 1}\ny: &y {<<: *x, p: 2, q: 3}\nz: {<<: [*y], r: 4}\n")
    assert chained["y"] == {"p": 2, "q": 3} and chained["z"] == {"p": 2, "q": 3, "r": 4}


def test_shipped_plausibility_config_uses_an_alias_and_loads():
    text = open("configs/plausibility.yaml").read()
    assert "&features" in text and "*features" in text
    data = parse_yaml(text)
    assert data["cvae"]["features"] == data["ar"]["features"]


def test_unknown_key_and_bad_values_are_named(tmp_path):
    with pytest.raises(ConfigError, match=r"c\.yaml: unknown key 'a\.widht'"):
        load_config(_write(tmp_path, "a:\n  widht: 2\n"), Outer)
    with pytest.raises(ConfigError, match=r"color: unknown value 'green'"):
        load_config(_write(tmp_path, "color: green\n"), Outer)
    with pytest.raises(ConfigError, match=r"a: width must be > 0, got -1.0"):
        load_config(_write(tmp_path, "a: {width: -1}\n"), Outer)
    with pytest.raises(ConfigError, match=r"a\.sizes\[1\]: expected an integer"):
        load_config(_write(tmp_path, "a: {sizes: [1, x]}\n"), Outer)
    with pytest.raises(ConfigError, match=r"cannot read config"):
        load_config(tmp_path / "missing.yaml", Outer)


def test_empty_file_gives_the_defaults(tmp_path):
    assert load_config(_write(tmp_path, ""), Outer) == Outer()
    assert load_config(None, Outer) == Outer()


def test_overrides_apply_over_the_file_and_are_checked(tmp_path):
    path = _write(tmp_path, "n: 3\na:\n  width: 2.0\n")
    over = [parse_override("a.sizes=[4, 5]"), parse_override("n=7"), parse_override("label=x")]
    cfg = load_config(path, Outer, over)
    assert cfg.n == 7 and cfg.a == Inner(2.0, (4, 5)) and cfg.label == "x"
    assert cfg.b == Inner()
    with pytest.raises(ConfigError, match=r"command line: unknown key 'a\.depth'"):
        load_config(path, Outer, [parse_override("a.depth=1")])
    with pytest.raises(ConfigError, match=r"unknown key 'n\.x' \('n' is not a section\)"):
        load_config(path, Outer, [("n.x", 1)])
    with pytest.raises(ConfigError, match=r"command line: n: expected an integer, got 'lots'"):
        load_config(path, Outer, [parse_override("n=lots")])


def test_overrides_do_not_mutate_the_callers_mapping():
    data = {"a": {"width": 2.0}}
    out = apply_overrides(Outer, data, [("a.width", 3.0)])
    assert data == {"a": {"width": 2.0}} and out == {"a": {"width": 3.0}}


@pytest.mark.parametrize("token", ["novalue", "=3", "a..b=1", "1x=2", "a-b=1"])
def test_malformed_override_is_refused(token):
    with pytest.raises(ConfigError, match="is not key=value"):
        parse_override(token)


def test_override_values_are_yaml():
    assert parse_override("a.sizes=[1, 2]") == ("a.sizes", [1, 2])
    assert parse_override("label=null") == ("label", None)
    assert parse_override("x=true") == ("x", True)
    assert parse_override("x=a=b") == ("x", "a=b")


def test_to_dict_round_trips_through_build():
    cfg = Outer(n=2, color=Color.BLUE, a=Inner(3.0, (1, 2)))
    assert build(Outer, to_dict(cfg)) == cfg


def test_config_package_imports_only_errors_from_marl_edit():
    code = (
        "import sys, marl_edit.config\n"
        "print(sorted(m for m in sys.modules if m.startswith('marl_edit')))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    mods = set(eval(out.stdout))
    assert mods <= {"marl_edit", "marl_edit.config", "marl_edit.config.loader", "marl_edit.errors"}


def test_yaml_booleans_name_off_on_enum_members():
    """``mode=off`` is YAML 1.1's False: an enum with an "off" member takes it as that."""
    from marl_edit.config import build
    from marl_edit.record.policy import RecordMode

    @dataclasses.dataclass(frozen=True)
    class C:
        mode: RecordMode = RecordMode.EVERY

    assert build(C, {"mode": parse_override("mode=off")[1]}).mode is RecordMode.OFF
    with pytest.raises(ConfigError, match="unknown value True"):
        build(C, {"mode": True})  # no "on" member: still an error naming the value


def test_a_yaml_alias_bomb_is_refused_in_milliseconds(tmp_path):
    """Nine levels of nine aliases (344 bytes) expand to 387 million strings: refused, by the
    expanded size, before anything is built (it took gigabytes and a 72 MB error line)."""
    import time

    from marl_edit.cli import main

    levels = ['a0: &a0 ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]']
    for i in range(1, 9):
        levels.append(f"a{i}: &a{i} [" + ", ".join([f"*a{i - 1}"] * 9) + "]")
    f = tmp_path / "bomb.yaml"
    f.write_text("\n".join(levels) + "\n")
    t = time.perf_counter()
    with pytest.raises(ConfigError, match="expands to more than 100000 nodes"):
        parse_yaml(f.read_text())
    assert time.perf_counter() - t < 5.0
    assert main(["check-config", "stress", str(f)]) == 2


def test_sizes_and_seeds_have_upper_bounds_named_in_one_line(capsys):
    from marl_edit.cli import main

    for flag, value, bound in [
        ("--seed", "99999999999999999999999", "9223372036854775807"),
        ("--episodes", "100000000000000000000", "10000000"),
        ("--pool-size", "1000000000000", "1000000"),
    ]:
        assert main(["stress", flag, value, "--out", "/nonexistent/never"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and f"must be <= {bound}, got {value}" in err[0], err


def test_an_error_quotes_at_most_a_few_hundred_characters_of_a_value(tmp_path):
    f = tmp_path / "long.yaml"
    f.write_text("n: [" + ", ".join(["1"] * 50_000) + "]\n")
    with pytest.raises(ConfigError) as e:
        load_config(f, Outer)
    assert len(str(e.value)) < 400 and "n" in str(e.value)
