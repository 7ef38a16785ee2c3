"""Tests of the scenario file format: bit-identical roundtrip, atomic writes, malformed files.

Malformed files are written with ``safetensors.torch.save_file`` directly, starting from the
tensors and metadata of a good file and breaking one thing at a time.
"""

from __future__ import annotations

import json

import pytest
import torch
from safetensors.torch import save_file

from marl_edit.scenario import AgentType, Scenario, ScenarioError, load, save
from marl_edit.scenario.io import FORMAT, VERSION
from marl_edit.scenario.scenario import FIELDS


def make_scene(B: int = 2, N: int = 3, T: int = 6, L: int = 2, P: int = 4) -> Scenario:
    """A valid batch filled with identifiable pseudo-random data (fixed generator)."""
    g = torch.Generator().manual_seed(1234)
    valid = torch.rand(B, N, T, generator=g) > 0.3
    valid[:, 0] = True
    lane_valid = torch.ones(B, L, P, dtype=torch.bool)
    lane_valid[0, 1, 2:] = False
    return Scenario(
        agent_xy=torch.randn(B, N, T, 2, generator=g) * 50,
        agent_yaw=torch.randn(B, N, T, generator=g),
        agent_speed=torch.rand(B, N, T, generator=g) * 30,
        agent_valid=valid,
        agent_size=torch.rand(B, N, 2, generator=g) + 1.0,
        agent_type=torch.randint(0, len(AgentType), (B, N), generator=g),
        lane_xy=torch.randn(B, L, P, 2, generator=g) * 100,
        lane_valid=lane_valid,
        lane_width=torch.rand(B, L, generator=g) + 3.0,
        lane_speed_limit=torch.rand(B, L, generator=g) * 30,
        lane_left=torch.tensor([[-1, 0]]).expand(B, L).contiguous(),
        lane_right=torch.tensor([[1, -1]]).expand(B, L).contiguous(),
        lane_succ=torch.tensor([[[1, -1], [-1, -1]]]).expand(B, L, 2).contiguous(),
        region_box=torch.tensor([[[1.0, 2.0, 0.3, 4.0, 5.0]]]).expand(B, 1, 5).contiguous(),
        region_valid=torch.tensor([[True], [False]])[:B],
        dt=0.1,
        t_now=3,
        scenario_id=tuple(f"synthetic:{i}" for i in range(B)),
    ).validate()


def good_parts(scene: Scenario) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    tensors = {k: v.clone() for k, v in scene.tensors().items()}
    meta = {
        "format": FORMAT,
        "version": VERSION,
        "dt": repr(scene.dt),
        "t_now": str(scene.t_now),
        "scenario_id": json.dumps(list(scene.scenario_id)),
    }
    return tensors, meta


def write(tmp_path, tensors, meta, name: str = "bad.scn.safetensors"):
    path = tmp_path / name
    save_file(tensors, str(path), metadata=meta)
    return path


def expect_load_error(path, *fragments: str) -> str:
    with pytest.raises(ScenarioError) as info:
        load(path)
    msg = str(info.value)
    assert str(path) in msg, f"file name not in {msg!r}"
    for frag in fragments:
        assert frag in msg, f"{frag!r} not in {msg!r}"
    return msg


# ----------------------------------------------------------------------------- roundtrip
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("dt", [0.1, 1 / 3])
def test_roundtrip_is_bit_identical(tmp_path, dtype, dt):
    scene = make_scene().to(dtype=dtype).replace(dt=dt)
    path = save(scene, tmp_path / "a.scn.safetensors")
    assert path == tmp_path / "a.scn.safetensors" and path.is_file()
    back = load(path)
    for k in FIELDS:
        a, b = getattr(scene, k), getattr(back, k)
        assert a.dtype == b.dtype, k
        assert a.shape == b.shape, k
        assert torch.equal(a, b), k
    assert back.dt == dt  # exact, not approximately
    assert back.t_now == scene.t_now
    assert back.scenario_id == scene.scenario_id


def test_roundtrip_of_empty_scenario_id(tmp_path):
    scene = make_scene().replace(scenario_id=())
    back = load(save(scene, tmp_path / "a.scn.safetensors"))
    assert back.scenario_id == ()


def test_roundtrip_of_a_non_contiguous_view(tmp_path):
    scene = make_scene()
    scene = scene.replace(agent_xy=scene.agent_xy.transpose(0, 1).contiguous().transpose(0, 1))
    assert not scene.agent_xy.is_contiguous()
    back = load(save(scene, tmp_path / "a.scn.safetensors"))
    assert torch.equal(back.agent_xy, scene.agent_xy)


def test_save_creates_parent_dirs_and_leaves_no_temp_file(tmp_path):
    path = tmp_path / "deep" / "er" / "a.scn.safetensors"
    save(make_scene(), path)
    assert sorted(p.name for p in path.parent.iterdir()) == ["a.scn.safetensors"]
    assert not list(tmp_path.rglob("*.tmp"))


def test_save_overwrites_atomically(tmp_path):
    path = tmp_path / "a.scn.safetensors"
    save(make_scene(), path)
    other = make_scene().replace(t_now=4)
    save(other, path)
    assert load(path).t_now == 4
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.scn.safetensors"]


def test_save_refuses_an_invalid_scenario_and_writes_nothing(tmp_path):
    scene = make_scene()
    bad = scene.replace(lane_width=-scene.lane_width)
    with pytest.raises(ScenarioError, match="lane_width"):
        save(bad, tmp_path / "a.scn.safetensors")
    assert list(tmp_path.iterdir()) == []


# ----------------------------------------------------------------------------- malformed files
def test_missing_file(tmp_path):
    expect_load_error(tmp_path / "nope.scn.safetensors", "no such")


def test_directory_is_not_a_file(tmp_path):
    expect_load_error(tmp_path, "no such")


def test_random_bytes_are_not_a_safetensors_file(tmp_path):
    path = tmp_path / "junk.scn.safetensors"
    g = torch.Generator().manual_seed(0)
    path.write_bytes(bytes(torch.randint(0, 256, (4096,), generator=g, dtype=torch.uint8).tolist()))
    expect_load_error(path, "not a readable safetensors")


def test_truncated_file(tmp_path):
    path = save(make_scene(), tmp_path / "a.scn.safetensors")
    path.write_bytes(path.read_bytes()[:200])
    expect_load_error(path, "not a readable safetensors")


@pytest.mark.parametrize(
    ("key", "value"), [("format", "something-else"), ("version", "3"), ("format", None)]
)
def test_wrong_format_or_version_metadata(tmp_path, key, value):
    tensors, meta = good_parts(make_scene())
    if value is None:
        del meta[key]
    else:
        meta[key] = value
    path = write(tmp_path, tensors, meta)
    expect_load_error(path, f"(metadata): field '{key}'", repr(value))


def test_no_metadata_at_all(tmp_path):
    tensors, _ = good_parts(make_scene())
    path = write(tmp_path, tensors, None)
    expect_load_error(path, "(metadata): field 'format'")


@pytest.mark.parametrize("field", ["agent_xy", "lane_succ", "region_valid"])
def test_missing_field(tmp_path, field):
    tensors, meta = good_parts(make_scene())
    del tensors[field]
    path = write(tmp_path, tensors, meta)
    expect_load_error(path, f"field '{field}'", "missing")


def test_extra_unknown_field(tmp_path):
    tensors, meta = good_parts(make_scene())
    tensors["agent_colour"] = torch.zeros(2, 3)
    path = write(tmp_path, tensors, meta)
    expect_load_error(path, "unknown field 'agent_colour'")


@pytest.mark.parametrize(
    ("key", "value", "fragments"),
    [
        ("dt", "ten", ("metadata field 'dt'", "'ten'")),
        ("dt", None, ("metadata field 'dt'", "None")),
        ("dt", "nan", ("field 'dt'", "nan")),
        ("dt", "-0.1", ("field 'dt'", "-0.1")),
        ("t_now", "1.5", ("metadata field 't_now'", "'1.5'")),
        ("t_now", None, ("metadata field 't_now'",)),
        ("t_now", "6", ("field 't_now'", "6")),
        ("scenario_id", "not json", ("metadata field 'scenario_id'",)),
        ("scenario_id", "[1, 2]", ("metadata field 'scenario_id'",)),
        ("scenario_id", '["only-one"]', ("field 'scenario_id'", "1 entries for 2")),
    ],
)
def test_bad_scalar_metadata(tmp_path, key, value, fragments):
    tensors, meta = good_parts(make_scene(T=6))
    if value is None:
        del meta[key]
    else:
        meta[key] = value
    path = write(tmp_path, tensors, meta)
    expect_load_error(path, *fragments)


def test_field_with_wrong_shape(tmp_path):
    tensors, meta = good_parts(make_scene(T=6))
    tensors["agent_yaw"] = torch.zeros(2, 3, 7)
    path = write(tmp_path, tensors, meta)
    expect_load_error(path, "field 'agent_yaw'", "size 7", "expected 6")


def test_field_with_wrong_dtype(tmp_path):
    tensors, meta = good_parts(make_scene())
    tensors["agent_valid"] = tensors["agent_valid"].float()
    path = write(tmp_path, tensors, meta)
    expect_load_error(path, "field 'agent_valid'", "bool")


def test_nan_inside_a_field_is_caught_by_validate(tmp_path):
    tensors, meta = good_parts(make_scene())
    tensors["agent_speed"][1, 0, 2] = float("nan")  # agent 0 is valid at every step
    path = write(tmp_path, tensors, meta)
    expect_load_error(path, "field 'agent_speed'", "nan", "(1, 0, 2)")


def test_good_hand_written_file_loads(tmp_path):
    """The malformed-file helper itself writes loadable files (so the tests above are fair)."""
    scene = make_scene()
    tensors, meta = good_parts(scene)
    back = load(write(tmp_path, tensors, meta))
    assert all(torch.equal(getattr(back, k), getattr(scene, k)) for k in FIELDS)


def test_version_1_file_loads_with_the_old_drivable_area(tmp_path):
    """A version-1 file (no lane_half_width / lane_open) still loads: constant strips of its
    lane_width and closed ends, which is what version 1 meant."""
    scene = make_scene()
    tensors, meta = good_parts(scene)
    for k in ("lane_half_width", "lane_open"):
        del tensors[k]
    meta["version"] = "1"
    got = load(write(tmp_path, tensors, meta))
    want = (scene.lane_width / 2)[:, :, None, None] * scene.lane_valid[..., None]
    assert torch.equal(got.lane_half_width, want.expand(-1, -1, -1, 2))
    assert not got.lane_open.any()


def test_version_2_needs_the_extent(tmp_path):
    tensors, meta = good_parts(make_scene())
    del tensors["lane_half_width"]
    expect_load_error(write(tmp_path, tensors, meta), "field 'lane_half_width' is missing")


def test_extent_round_trip_and_negative_refused(tmp_path):
    scene = make_scene()
    half = scene.lane_half_width.clone()
    half[0, 0, 1, 0] = 0.7
    opened = scene.lane_open.clone()
    opened[1, 0, 1] = True
    scene = scene.replace(lane_half_width=half, lane_open=opened)
    got = load(save(scene, tmp_path / "x.scn.safetensors"))
    assert torch.equal(got.lane_half_width, half) and torch.equal(got.lane_open, opened)
    half[0, 0, 1, 0] = -0.1
    with pytest.raises(ScenarioError, match="lane_half_width' must be >= 0"):
        scene.replace(lane_half_width=half).validate()


def test_the_same_scenario_gives_the_same_file_bytes_in_every_process(tmp_path):
    """safetensors' writer orders the metadata at random; the saved files of one scenario are
    byte-identical within a process and in another one, and still load."""
    import subprocess
    import sys

    from marl_edit.sources.synthetic import AgentSpec, make_scenario

    sc = make_scenario([AgentSpec(0.0, 0.0, speed=20.0), AgentSpec(30.0, 4.0)])
    files = [save(sc, tmp_path / f"{i}.scn.safetensors") for i in range(4)]
    code = (
        "import sys; from marl_edit.scenario import io; io.save(io.load(sys.argv[1]), sys.argv[2])"
    )
    other = tmp_path / "other.scn.safetensors"
    subprocess.run([sys.executable, "-c", code, str(files[0]), str(other)], check=True)
    data = {f.read_bytes() for f in [*files, other]}
    assert len(data) == 1
    back = load(other)
    assert torch.equal(back.agent_xy, sc.agent_xy) and back.scenario_id == sc.scenario_id
