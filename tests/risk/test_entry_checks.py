"""AnchorRisk and reward check their input on entry; fuzzed corruptions are refused by name."""

import dataclasses
import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from marl_edit.errors import InputError, MarlEditError
from marl_edit.risk import AnchorKind, AnchorRisk, RiskConfig, RiskResult, reward
from marl_edit.scenario.scenario import FIELDS
from marl_edit.sources.synthetic import AgentSpec, make_scenario
from marl_edit.testing import corruption as C
from marl_edit.testing.syncs import count_host_syncs

BATCH = C.ragged_batch()
RISK = AnchorRisk()
FUZZ = settings(derandomize=True, max_examples=40, deadline=None)
NON_FINITE = st.sampled_from([math.nan, math.inf, -math.inf])


def refused(sc, name: str, anchors=None, model=RISK) -> str:
    with pytest.raises(InputError) as e:
        model(sc, anchors)
    msg = str(e.value)
    assert f"'{name}'" in msg and msg.startswith("AnchorRisk"), msg
    return msg


def stopped_car_ahead(**obstacle):
    """The AV at 15 m/s, a stopped car 30 m ahead in its lane: keeping the lane without braking
    hits it."""
    return make_scenario(
        [AgentSpec(0.0, 4.0, speed=15.0), AgentSpec(30.0, 4.0, **obstacle)], steps=61, t_now=10
    )


# ------------------------------------------------------------------ the motivating failures
def test_nan_obstacle_is_refused_not_dropped():
    sc = stopped_car_ahead()
    clean = RISK(sc)
    assert clean.hit_agent[0].any()  # the obstacle matters
    xy = sc.agent_xy.clone()
    xy[0, 1, 25, 0] = math.nan  # one valid step of the obstacle
    msg = refused(sc.replace(agent_xy=xy), "agent_xy")
    assert "(0, 1, 25, 0)" in msg and "nan" in msg


def test_nan_obstacle_size_is_refused():
    sc = stopped_car_ahead()
    size = sc.agent_size.clone()
    size[0, 1, 0] = math.nan
    refused(sc.replace(agent_size=size), "agent_size")
    size[0, 1, 0] = -5.0
    refused(sc.replace(agent_size=size), "agent_size")


def test_masked_nan_is_ignored_and_gives_the_clean_result():
    clean = RISK(BATCH)
    for field in C.MASKED_FLOAT_FIELDS:
        idx = C.entries(~C.real_mask(BATCH, field))
        sc = BATCH
        for loc in idx[:: max(1, len(idx) // 7)].tolist():  # several masked entries at once
            sc = C.with_value(sc, field, tuple(loc), math.nan)
        res = RISK(sc)
        assert torch.isfinite(res.risk).all() and torch.isfinite(res.time_weighted_risk).all(), (
            field
        )
        assert torch.equal(res.safe, clean.safe), field
        assert torch.equal(res.first_unsafe_step, clean.first_unsafe_step), field


def test_av_must_be_valid_at_t_now():
    valid = BATCH.agent_valid.clone()
    valid[1, 0, BATCH.t_now] = False
    for call in (lambda sc: RISK(sc), lambda sc: RISK.anchors(sc)):
        with pytest.raises(
            InputError, match=r"AV \(agent 0\) is not valid at t_now=10 in scenario 1"
        ):
            call(BATCH.replace(agent_valid=valid))


def test_grid_anchors_and_road_check_need_lanes():
    valid = BATCH.lane_valid.clone()
    valid[2] = False
    sc = BATCH.replace(lane_valid=valid)
    with pytest.raises(InputError, match="scenario 2 has no valid lane"):
        RISK(sc)
    with pytest.raises(InputError, match="scenario 2 has no valid lane"):
        RISK.anchors(sc)
    clustered = AnchorRisk(RiskConfig(anchor_kind=AnchorKind.CLUSTERED, check_road=False))
    res = clustered(sc)  # neither needs a lane
    assert torch.isfinite(res.risk).all()
    with pytest.raises(InputError, match="no valid lane"):
        AnchorRisk(RiskConfig(anchor_kind=AnchorKind.CLUSTERED))(sc)  # the road check does


def test_empty_batch_and_bad_type():
    with pytest.raises(InputError, match=r"empty \(B = 0\)"):
        RISK(BATCH.index([]))
    with pytest.raises(InputError, match="argument 'scenario' must be a Scenario"):
        RISK(BATCH.tensors())


def test_anchors_of_wrong_batch_shape_or_values():
    anchors = RISK.anchors(BATCH)
    with pytest.raises(InputError, match="anchor sets"):
        RISK(BATCH, anchors.index([0, 1]))
    st_ = anchors.state
    bad = [
        (dataclasses.replace(anchors, state=st_[..., :3]), "anchors.state"),
        (dataclasses.replace(anchors, state=st_[:, :, :1]), "anchors.state"),
        (dataclasses.replace(anchors, exists=anchors.exists[:, :4]), "anchors.exists"),
        (dataclasses.replace(anchors, exists=anchors.exists.float()), "anchors.exists"),
        (dataclasses.replace(anchors, names=anchors.names[:2]), "anchors.names"),
        (dataclasses.replace(anchors, dt=0.2), "anchors.dt"),
    ]
    nan = st_.clone()
    nan[1, 4, 7, 2] = math.nan
    bad.append((dataclasses.replace(anchors, state=nan), "anchors.state"))
    for a, name in bad:
        msg = refused(BATCH, name, a)
        if a.state is nan:
            assert "(1, 4, 7, 2)" in msg
    with pytest.raises(InputError, match="argument 'anchors' must be an Anchors"):
        RISK(BATCH, anchors.state)
    assert torch.equal(RISK(BATCH, anchors).safe, RISK(BATCH).safe)


def test_reward_checks_its_result():
    res = RISK(BATCH)
    r = reward(res)
    assert torch.isfinite(r).all()
    broken = dataclasses.replace(res, risk=torch.tensor([0.1, math.nan, 0.3]))
    with pytest.raises(InputError, match=r"reward: field 'result.risk'.*nan.*index \(1,\)"):
        reward(broken)
    with pytest.raises(InputError, match="result.risk"):
        reward(dataclasses.replace(res, risk=torch.tensor([0.1, 1.5, 0.3])))
    with pytest.raises(InputError, match="result.solvable"):
        reward(dataclasses.replace(res, solvable=res.solvable[:2]))
    with pytest.raises(InputError, match="argument 'result' must be a RiskResult"):
        reward(res.risk)
    with pytest.raises(MarlEditError, match="unsolvable_penalty"):
        RiskConfig(unsolvable_penalty=math.nan)
    assert isinstance(res, RiskResult)


def test_entry_checks_read_the_host_once():
    anchors = RISK.anchors(BATCH)
    with count_host_syncs() as checked:
        RISK.anchors(BATCH)
    with count_host_syncs() as unchecked:
        RISK._anchors(BATCH)
    assert checked[0] == unchecked[0] + 1
    with count_host_syncs() as n:  # everything __call__ checks, passed anchors included
        RISK._check(BATCH, "AnchorRisk", anchors, need_road=True)
    assert n[0] == 1
    res = RISK(BATCH, anchors)
    with count_host_syncs() as n:
        reward(res)
    assert n[0] == 1


def test_config_errors_are_project_errors():
    with pytest.raises(MarlEditError, match="window"):
        RiskConfig(window=0)


# ------------------------------------------------------------------------------- fuzzing
@FUZZ
@given(field=st.sampled_from(C.MASKED_FLOAT_FIELDS), pick=st.integers(0, 10**6), value=NON_FINITE)
def test_fuzz_non_finite_real_entry_is_named(field, pick, value):
    loc = C.pick_entry(C.real_mask(BATCH, field), pick)
    msg = refused(C.with_value(BATCH, field, loc, value), field)
    assert str(loc) in msg


@FUZZ
@given(field=st.sampled_from(C.MASKED_FLOAT_FIELDS), pick=st.integers(0, 10**6), value=NON_FINITE)
def test_fuzz_non_finite_masked_entry_gives_finite_risk(field, pick, value):
    loc = C.pick_entry(~C.real_mask(BATCH, field), pick)
    res = RISK(C.with_value(BATCH, field, loc, value))
    assert torch.isfinite(res.risk).all() and torch.isfinite(reward(res)).all()
    assert torch.equal(res.safe, CLEAN.safe)


CLEAN = RISK(BATCH)


@FUZZ
@given(
    field=st.sampled_from(C.POSITIVE_FIELDS),
    pick=st.integers(0, 10**6),
    value=st.sampled_from([0.0, -1e-3, -5.0]),
)
def test_fuzz_non_positive_size_is_named(field, pick, value):
    refused(
        C.with_value(BATCH, field, C.pick_entry(C.positive_mask(BATCH, field), pick), value), field
    )


@FUZZ
@given(field=st.sampled_from(list(FIELDS)), extra=st.booleans(), pick=st.integers(0, 10**6))
def test_fuzz_wrong_dtype_or_shape_is_named(field, extra, pick):
    refused(C.with_dtype(BATCH, field), field)
    refused(C.with_rank(BATCH, field, extra), field)
    axes = C.size_axes(field)
    refused(C.with_axis_size(BATCH, field, axes[pick % len(axes)]), field)


@FUZZ
@given(
    field=st.sampled_from(C.INDEX_FIELDS),
    pick=st.integers(0, 10**6),
    offset=st.sampled_from([0, 1, 7, -3, -100]),
)
def test_fuzz_out_of_range_lane_index_is_named(field, pick, offset):
    refused(C.with_bad_lane_index(BATCH, field, pick, offset), field)


@FUZZ
@given(
    dt=st.sampled_from([0.0, -0.1, math.nan, math.inf]),
    t_now=st.sampled_from([-1, 61, 100]),
)
def test_fuzz_bad_dt_or_t_now_is_named(dt, t_now):
    refused(BATCH.replace(dt=dt), "dt")
    refused(BATCH.replace(t_now=t_now), "t_now")
