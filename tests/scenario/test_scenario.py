"""Tests of the canonical Scenario type: validate(), derived properties and batch helpers.

Every scene here is hand-built and small, with values chosen so that a mistake shows up exactly
(speeds and time steps that are exact in binary floating point, identifiable per-scenario data).
"""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from marl_edit.scenario import AgentType, Scenario, ScenarioError
from marl_edit.scenario.scenario import FIELDS, FLOAT_FIELDS

DT = 0.25  # [s] exact in binary, so finite differences below are exact


def make_scene(
    B: int = 1,
    N: int = 2,
    T: int = 5,
    L: int = 2,
    P: int = 3,
    S: int = 1,
    R: int = 1,
    *,
    tag: float = 0.0,
    t_now: int = 2,
    dt: float = DT,
    scenario_id: tuple[str, ...] | None = None,
) -> Scenario:
    """A valid scene whose values identify (scenario, agent, step); ``tag`` offsets x."""
    b = torch.arange(B, dtype=torch.float32)[:, None, None]
    n = torch.arange(N, dtype=torch.float32)[None, :, None]
    t = torch.arange(T, dtype=torch.float32)[None, None, :]
    x = tag + 100.0 * b + 10.0 * t + 0.0 * n
    y = 4.0 * n + 0.0 * t + 0.0 * b
    lane_x = torch.arange(P, dtype=torch.float32)[None, None, :] * 5.0 + tag
    lane_y = torch.arange(L, dtype=torch.float32)[None, :, None] * 4.0
    lane_xy = torch.stack(torch.broadcast_tensors(lane_x, lane_y), -1).expand(B, L, P, 2)
    left = torch.arange(L)[None].expand(B, L) - 1
    right = torch.arange(L)[None].expand(B, L) + 1
    right = torch.where(right >= L, -1, right)
    return Scenario(
        agent_xy=torch.stack([x.expand(B, N, T), y.expand(B, N, T)], -1).contiguous(),
        agent_yaw=torch.zeros(B, N, T),
        agent_speed=torch.full((B, N, T), 10.0 / dt),
        agent_valid=torch.ones(B, N, T, dtype=torch.bool),
        agent_size=torch.tensor([4.0, 2.0]).expand(B, N, 2).contiguous(),
        agent_type=torch.full((B, N), int(AgentType.CAR), dtype=torch.long),
        lane_xy=lane_xy.contiguous(),
        lane_valid=torch.ones(B, L, P, dtype=torch.bool),
        lane_width=torch.full((B, L), 4.0),
        lane_speed_limit=torch.full((B, L), 30.0),
        lane_left=left.contiguous(),
        lane_right=right.contiguous(),
        lane_succ=torch.full((B, L, S), -1, dtype=torch.long),
        region_box=torch.tensor([50.0, 20.0, 0.0, 2.0, 2.0]).expand(B, R, 5).contiguous(),
        region_valid=torch.ones(B, R, dtype=torch.bool),
        dt=dt,
        t_now=t_now,
        scenario_id=scenario_id if scenario_id is not None else tuple(f"s{i}" for i in range(B)),
    )


def with_value(scene: Scenario, field: str, index: tuple, value) -> Scenario:
    """A copy of ``scene`` with one element of one field set (the original is untouched)."""
    v = getattr(scene, field).clone()
    v[index] = value
    return scene.replace(**{field: v})


def expect_error(scene: Scenario, *fragments: str) -> str:
    with pytest.raises(ScenarioError) as info:
        scene.validate()
    msg = str(info.value)
    for frag in fragments:
        assert frag in msg, f"{frag!r} not in {msg!r}"
    return msg


# ----------------------------------------------------------------------------- validate: ok
def test_valid_scene_passes_and_returns_self():
    s = make_scene(B=2)
    assert s.validate() is s


def test_scenario_error_is_a_value_error():
    assert issubclass(ScenarioError, ValueError)


# ----------------------------------------------------------------------------- validate: values
def test_nan_position_at_valid_step_names_field_value_and_index():
    s = with_value(make_scene(), "agent_xy", (0, 1, 3, 0), float("nan"))
    expect_error(s, "'agent_xy'", "nan", "(0, 1, 3, 0)")


def test_nan_position_at_masked_step_is_rejected_too():
    s = make_scene()
    s = with_value(s, "agent_valid", (0, 1, 3), False)
    s = with_value(s, "agent_xy", (0, 1, 3, 0), float("nan"))
    expect_error(s, "'agent_xy'", "masked", "(0, 1, 3, 0)")


def test_nan_in_padded_lane_point_is_rejected():
    s = make_scene()
    s = with_value(s, "lane_valid", (0, 1, 2), False)
    s = with_value(s, "lane_xy", (0, 1, 2, 1), float("nan"))
    expect_error(s, "'lane_xy'", "masked")


def test_inf_speed_names_field_and_value():
    s = with_value(make_scene(), "agent_speed", (0, 0, 4), float("inf"))
    expect_error(s, "'agent_speed'", "inf", "(0, 0, 4)")


@pytest.mark.parametrize("value", [-1.5, 0.0])
def test_non_positive_agent_size_names_field_and_value(value):
    s = with_value(make_scene(), "agent_size", (0, 1, 1), value)
    expect_error(s, "'agent_size'", "> 0", str(value), "(0, 1, 1)")


def test_size_of_an_agent_that_never_exists_is_not_checked():
    s = make_scene()
    s = with_value(s, "agent_valid", (0, 1), False)
    s = with_value(s, "agent_size", (0, 1), 0.0)
    s.validate()


def test_negative_lane_width_names_field_and_value():
    s = with_value(make_scene(), "lane_width", (0, 1), -4.0)
    expect_error(s, "'lane_width'", "-4.0", "(0, 1)")


def test_zero_size_valid_region_is_rejected():
    s = with_value(make_scene(), "region_box", (0, 0, 4), 0.0)
    expect_error(s, "'region_box'")


# ----------------------------------------------------------------------------- validate: shapes
def test_agent_yaw_with_other_T_names_field_and_axis():
    s = make_scene(T=5)
    s = s.replace(agent_yaw=torch.zeros(1, 2, 6))
    expect_error(s, "'agent_yaw'", "(T)", "size 6", "expected 5")


def test_lane_valid_with_other_P_names_field_and_axis():
    s = make_scene(P=3)
    s = s.replace(lane_valid=torch.ones(1, 2, 4, dtype=torch.bool))
    expect_error(s, "'lane_valid'", "(P)", "size 4", "expected 3")


def test_agent_size_with_wrong_last_axis_is_rejected():
    s = make_scene().replace(agent_size=torch.ones(1, 2, 3))
    expect_error(s, "'agent_size'", "size 3", "expected 2")


def test_wrong_number_of_axes_is_rejected():
    s = make_scene().replace(lane_width=torch.full((1, 2, 1), 4.0))
    expect_error(s, "'lane_width'", "[B, L]", "(1, 2, 1)")


def test_non_tensor_field_is_rejected():
    s = make_scene().replace(agent_type=[[0, 0]])
    expect_error(s, "'agent_type'", "torch.Tensor", "list")


# ----------------------------------------------------------------------------- validate: dtypes
def test_float_mask_is_rejected():
    s = make_scene()
    s = s.replace(agent_valid=s.agent_valid.float())
    expect_error(s, "'agent_valid'", "bool", "torch.float32")


def test_float_agent_type_is_rejected():
    s = make_scene()
    s = s.replace(agent_type=s.agent_type.float())
    expect_error(s, "'agent_type'", "long", "torch.float32")


def test_integer_positions_are_rejected():
    s = make_scene()
    s = s.replace(agent_xy=s.agent_xy.long())
    expect_error(s, "'agent_xy'", "float", "torch.int64")


# ----------------------------------------------------------------------------- validate: indices
@pytest.mark.parametrize(
    ("field", "index", "value"),
    [("lane_left", (0, 0), 2), ("lane_succ", (0, 1, 0), 7), ("lane_succ", (0, 0, 0), -2)],
)
def test_lane_index_out_of_range_names_field_and_value(field, index, value):
    s = with_value(make_scene(L=2), field, index, value)
    expect_error(s, f"'{field}'", f"lane index {value}", "[-1, 2)")


@pytest.mark.parametrize("code", [8, -1])
def test_unknown_agent_type_code_names_field_and_value(code):
    s = with_value(make_scene(), "agent_type", (0, 1), code)
    expect_error(s, "'agent_type'", f"unknown code {code}")


def test_every_agent_type_code_is_accepted():
    s = make_scene(N=len(AgentType))
    s.replace(agent_type=torch.tensor([[int(a) for a in AgentType]])).validate()


def test_non_prefix_lane_valid_is_rejected():
    s = with_value(make_scene(P=3), "lane_valid", (0, 1, 0), False)  # F, T, T
    expect_error(s, "'lane_valid'", "prefix")


def test_empty_lane_row_is_a_valid_prefix():
    s = with_value(make_scene(P=3), "lane_valid", (0, 1), False)
    s.validate()


# ----------------------------------------------------------------------------- validate: scalars
@pytest.mark.parametrize("dt", [0.0, -0.1, float("nan"), float("inf"), "0.1"])
def test_bad_dt_is_rejected(dt):
    expect_error(make_scene().replace(dt=dt), "'dt'", repr(dt))


@pytest.mark.parametrize("t_now", [-1, 5, 2.0])
def test_bad_t_now_is_rejected(t_now):
    expect_error(make_scene(T=5).replace(t_now=t_now), "'t_now'", repr(t_now), "[0, 5)")


def test_scenario_id_length_mismatch_is_rejected():
    s = make_scene(B=2).replace(scenario_id=("only-one",))
    expect_error(s, "'scenario_id'", "1 entries for 2 scenarios")


def test_empty_scenario_id_is_allowed():
    make_scene(B=2).replace(scenario_id=()).validate()


def test_source_prefixes_the_message():
    s = with_value(make_scene(), "lane_width", (0, 0), -1.0)
    with pytest.raises(ScenarioError, match=r"^some/file\.scn\.safetensors: field 'lane_width'"):
        s.validate(source="some/file.scn.safetensors")


# ----------------------------------------------------------------------------- derived
def constant_accel_scene(v0: float = 1.0, a: float = 2.0, T: int = 8) -> Scenario:
    """Agent 0: v = v0 + a t (all valid). Agent 1: same but step 4 masked with a junk speed."""
    s = make_scene(N=2, T=T, dt=DT)
    t = torch.arange(T, dtype=torch.float32) * DT
    v = (v0 + a * t).expand(1, 2, T).clone()
    v[0, 1, 4] = 1000.0  # junk under the mask: must not leak into accel / jerk
    valid = torch.ones(1, 2, T, dtype=torch.bool)
    valid[0, 1, 4] = False
    return s.replace(agent_speed=v, agent_valid=valid).validate()


def test_constant_acceleration_gives_exact_accel_and_zero_jerk():
    a = 2.0
    s = constant_accel_scene(a=a)
    T = s.num_steps
    assert s.logged_accel.shape == (1, 2, T - 1)
    assert s.logged_jerk.shape == (1, 2, T - 2)
    # Agent 0: every step valid, accel exactly a, jerk exactly 0.
    assert s.logged_accel_valid[0, 0].all()
    assert torch.equal(s.logged_accel[0, 0], torch.full((T - 1,), a))
    assert s.logged_jerk_valid[0, 0].all()
    assert torch.equal(s.logged_jerk[0, 0], torch.zeros(T - 2))
    # Agent 1: the pairs touching step 4 are invalid and read 0; the rest are exact.
    expected_av = torch.ones(T - 1, dtype=torch.bool)
    expected_av[[3, 4]] = False
    assert torch.equal(s.logged_accel_valid[0, 1], expected_av)
    assert torch.equal(s.logged_accel[0, 1], torch.where(expected_av, a, 0.0))
    expected_jv = torch.ones(T - 2, dtype=torch.bool)
    expected_jv[[2, 3, 4]] = False
    assert torch.equal(s.logged_jerk_valid[0, 1], expected_jv)
    assert torch.equal(s.logged_jerk[0, 1], torch.zeros(T - 2))


def test_speed_and_velocity_are_zero_where_invalid():
    s = constant_accel_scene()
    assert s.speed[0, 1, 4] == 0.0
    assert s.speed[0, 1, 3] == s.agent_speed[0, 1, 3]
    assert torch.equal(s.velocity[0, 1, 4], torch.zeros(2))
    # yaw = 0: velocity is (speed, 0).
    assert torch.equal(s.velocity[0, 0, :, 0], s.agent_speed[0, 0])
    assert torch.equal(s.velocity[0, 0, :, 1], torch.zeros(s.num_steps))


def test_acceleration_finite_difference_of_a_known_step():
    s = make_scene(N=1, T=3, dt=0.5)
    s = s.replace(agent_speed=torch.tensor([[[2.0, 3.0, 3.0]]]))
    assert torch.equal(s.logged_accel, torch.tensor([[[2.0, 0.0]]]))
    assert torch.equal(s.logged_jerk, torch.tensor([[[-4.0]]]))


def test_agent_box_shape_and_content():
    s = make_scene(B=2, N=3, T=4)
    box = s.agent_box
    assert box.shape == (2, 3, 4, 5)
    assert torch.equal(box[..., :2], s.agent_xy)
    assert torch.equal(box[..., 2], s.agent_yaw)
    assert torch.equal(box[..., 3:], s.agent_size[:, :, None].expand(-1, -1, 4, -1))


def test_corners_shape_and_axis_aligned_values():
    s = make_scene(B=2, N=3, T=4)
    c = s.corners
    assert c.shape == (2, 3, 4, 4, 2)
    x, y = s.agent_xy[1, 2, 3].tolist()
    # yaw 0, length 4, width 2: rear-left is (-l/2, -w/2) in the y-right frame, then CCW.
    expected = torch.tensor([[x - 2, y - 1], [x + 2, y - 1], [x + 2, y + 1], [x - 2, y + 1]])
    assert torch.allclose(c[1, 2, 3], expected)
    assert torch.allclose(c.mean(-2), s.agent_xy, atol=1e-5)


def test_lane_length_of_known_polylines_ignores_padded_points():
    s = make_scene(L=2, P=4)
    xy = torch.tensor(
        [
            [[0.0, 0.0], [3.0, 0.0], [3.0, 4.0], [99.0, 99.0]],
            [[0.0, 0.0], [0.0, 10.0], [0, 0], [0, 0]],
        ]
    )[None]
    valid = torch.tensor([[True, True, True, False], [True, True, False, False]])[None]
    s = s.replace(lane_xy=xy, lane_valid=valid).validate()
    assert torch.allclose(s.lane_length, torch.tensor([[7.0, 10.0]]))


def test_state_at_stacks_position_yaw_speed():
    s = make_scene(B=2, N=3, T=5)
    s = s.replace(
        agent_yaw=torch.arange(30.0).view(2, 3, 5), agent_speed=-torch.arange(30.0).view(2, 3, 5)
    )
    st = s.state_at(2)
    assert st.shape == (2, 3, 4)
    assert torch.equal(st[..., :2], s.agent_xy[:, :, 2])
    assert torch.equal(st[..., 2], s.agent_yaw[:, :, 2])
    assert torch.equal(st[..., 3], s.agent_speed[:, :, 2])


def test_sizes_and_agent_exists():
    s = make_scene(B=2, N=3, T=5, L=4)
    s = with_value(s, "agent_valid", (1, 2), False)
    assert (s.batch_size, s.num_agents, s.num_steps, s.num_lanes, len(s)) == (2, 3, 5, 4, 2)
    assert torch.equal(s.agent_exists, torch.tensor([[True, True, True], [True, True, False]]))


# ----------------------------------------------------------------------------- index
def batch_of_four() -> Scenario:
    return make_scene(B=4, scenario_id=("a", "b", "c", "d"))


def assert_selects(out: Scenario, full: Scenario, ids: list[int]):
    assert out.batch_size == len(ids)
    for k in FIELDS:
        assert torch.equal(getattr(out, k), getattr(full, k)[ids]), k
    assert out.scenario_id == tuple(full.scenario_id[i] for i in ids)
    assert (out.dt, out.t_now) == (full.dt, full.t_now)


@pytest.mark.parametrize(
    ("idx", "ids"),
    [
        (2, [2]),
        (-1, [3]),
        (slice(1, 3), [1, 2]),
        (slice(None, None, -2), [3, 1]),
        ([3, 0], [3, 0]),
        ((1,), [1]),
        (torch.tensor([2, 2, 0]), [2, 2, 0]),
        (torch.tensor(1), [1]),
        (torch.tensor([False, True, False, True]), [1, 3]),
    ],
    ids=["int", "negative", "slice", "reverse-slice", "list", "tuple", "tensor", "0d", "mask"],
)
def test_index_selects_along_batch(idx, ids):
    s = batch_of_four()
    assert_selects(s.index(idx), s, ids)
    assert_selects(s[idx], s, ids)


def test_index_out_of_range_raises():
    s = batch_of_four()
    with pytest.raises(IndexError):
        s.index(4)
    with pytest.raises(IndexError):
        s.index(-5)
    with pytest.raises(IndexError):
        s.index(torch.tensor([True, False]))


def test_index_without_scenario_id():
    s = batch_of_four().replace(scenario_id=())
    assert s.index([1, 2]).scenario_id == ()


# ----------------------------------------------------------------------------- stack / pad
def test_stack_pads_every_axis_to_the_largest():
    a = make_scene(B=1, N=2, L=1, P=2, S=1, R=1, tag=1000.0, scenario_id=("a",))
    b = make_scene(B=2, N=3, L=3, P=4, S=2, R=2, tag=2000.0, scenario_id=("b0", "b1"))
    b = with_value(b, "lane_succ", (0, 0, 1), 2)
    out = Scenario.stack([a, b]).validate()
    assert out.batch_size == 3
    assert out.agent_xy.shape == (3, 3, 5, 2)
    assert out.lane_xy.shape == (3, 3, 4, 2)
    assert out.lane_succ.shape == (3, 3, 2)
    assert out.region_box.shape == (3, 2, 5)
    assert out.scenario_id == ("a", "b0", "b1")
    # Original data kept in place.
    assert torch.equal(out.agent_xy[0, :2], a.agent_xy[0])
    assert torch.equal(out.lane_xy[0, :1, :2], a.lane_xy[0])
    assert torch.equal(out.agent_xy[1:], b.agent_xy)
    assert torch.equal(out.lane_succ[1:], b.lane_succ)
    # Padded agent of scenario 0: invalid, type OTHER, zero state.
    assert not out.agent_valid[0, 2].any()
    assert out.agent_type[0, 2] == int(AgentType.OTHER)
    assert out.agent_type[0, :2].eq(int(AgentType.CAR)).all()
    assert torch.equal(out.agent_xy[0, 2], torch.zeros(5, 2))
    assert torch.equal(out.agent_size[0, 2], torch.zeros(2))
    # Padded lanes: no points, index fields -1.
    assert not out.lane_valid[0, 1:].any()
    assert not out.lane_valid[0, 0, 2:].any() and out.lane_valid[0, 0, :2].all()
    assert out.lane_left[0, 1:].eq(-1).all() and out.lane_right[0, 1:].eq(-1).all()
    assert out.lane_succ[0].eq(-1).all()
    assert out.lane_width[0, 1:].eq(0).all()
    # Padded region: invalid.
    assert torch.equal(out.region_valid[0], torch.tensor([True, False]))
    assert out.agent_type.dtype == torch.long and out.lane_succ.dtype == torch.long


def test_stack_drops_ids_if_any_scenario_has_none():
    a = make_scene(scenario_id=("a",))
    b = make_scene(scenario_id=())
    assert Scenario.stack([a, b]).scenario_id == ()


@pytest.mark.parametrize(
    "other",
    [
        dict(dt=0.5),
        dict(t_now=3),
        dict(T=6),
    ],
    ids=["dt", "t_now", "T"],
)
def test_stack_refuses_mismatched_time_axes(other):
    a = make_scene(T=5, t_now=2, dt=DT)
    b = make_scene(**{"T": 5, "t_now": 2, "dt": DT, **other})
    with pytest.raises(ScenarioError, match="dt/t_now/T differ"):
        Scenario.stack([a, b])


def test_stack_of_nothing_raises():
    with pytest.raises(ScenarioError, match="empty"):
        Scenario.stack([])


def test_pad_grows_but_never_truncates():
    s = make_scene(N=3, L=2, P=3, S=1, R=1)
    same = s.pad(agents=1, lanes=1, points=2, succ=1, regions=0)
    for k in FIELDS:
        assert torch.equal(getattr(same, k), getattr(s, k)), k
    big = s.pad(agents=5, lanes=4, points=6, succ=3, regions=2).validate()
    assert big.agent_xy.shape == (1, 5, 5, 2)
    assert big.lane_xy.shape == (1, 4, 6, 2)
    assert big.lane_succ.shape == (1, 4, 3)
    assert big.region_box.shape == (1, 2, 5)
    assert torch.equal(big.agent_xy[:, :3], s.agent_xy)
    assert big.agent_type[0, 3:].eq(int(AgentType.OTHER)).all()
    assert big.lane_succ[0, :, 1:].eq(-1).all()


# ----------------------------------------------------------------------------- replace / to
def test_replace_does_not_mutate_the_original():
    s = make_scene()
    xy = s.agent_xy
    before = xy.clone()
    new = s.replace(agent_xy=xy + 1.0, t_now=3)
    assert s.agent_xy is xy and torch.equal(s.agent_xy, before) and s.t_now == 2
    assert torch.equal(new.agent_xy, before + 1.0) and new.t_now == 3
    assert new.lane_xy is s.lane_xy


def test_scenario_is_frozen():
    s = make_scene()
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.agent_xy = torch.zeros(1)  # type: ignore[misc]


def test_to_float64_converts_float_fields_only():
    s = make_scene(B=2)
    d = s.to(dtype=torch.float64)
    for k in FIELDS:
        src, dst = getattr(s, k), getattr(d, k)
        if k in FLOAT_FIELDS:
            assert dst.dtype == torch.float64, k
            assert torch.equal(dst, src.double()), k
        else:
            assert dst.dtype == src.dtype, k
            assert torch.equal(dst, src), k
    assert d.dtype == torch.float64
    assert (d.dt, d.t_now, d.scenario_id) == (s.dt, s.t_now, s.scenario_id)
    assert s.agent_xy.dtype == torch.float32
    d.validate()


def test_float_field_set_matches_the_schema():
    assert set(FLOAT_FIELDS) == {k for k, (kind, _) in FIELDS.items() if kind == "float"}
    assert "agent_type" not in FLOAT_FIELDS and "agent_valid" not in FLOAT_FIELDS


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_to_cuda_moves_every_field():
    s = make_scene(B=2).to("cuda")
    assert all(getattr(s, k).is_cuda for k in FIELDS)
    assert s.device.type == "cuda"
    s.validate()
    assert math.isclose(float(s.logged_accel.sum()), 0.0)
    assert s.index(torch.tensor([True, False], device="cuda")).batch_size == 1
