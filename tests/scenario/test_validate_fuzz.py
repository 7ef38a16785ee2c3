"""Fuzz: one random corruption of a valid ragged batch; ``validate`` names the corrupted field.

Deterministic (``derandomize=True``): the same examples run every time.
"""

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from marl_edit.scenario import ScenarioError
from marl_edit.scenario.scenario import FIELDS
from marl_edit.testing import corruption as C

BATCH = C.ragged_batch()
FUZZ = settings(derandomize=True, max_examples=60, deadline=None)
NON_FINITE = st.sampled_from([math.nan, math.inf, -math.inf])


def refused(sc, field: str) -> str:
    with pytest.raises(ScenarioError) as e:
        sc.validate()
    msg = str(e.value)
    assert f"'{field}'" in msg, msg
    return msg


def test_the_batch_is_valid_and_has_masked_entries():
    BATCH.validate()
    for field in C.MASKED_FLOAT_FIELDS:
        mask = C.real_mask(BATCH, field)
        assert mask.any() and not mask.all(), field


@FUZZ
@given(field=st.sampled_from(C.MASKED_FLOAT_FIELDS), pick=st.integers(0, 10**6), value=NON_FINITE)
def test_non_finite_real_entry_is_named(field, pick, value):
    loc = C.pick_entry(C.real_mask(BATCH, field), pick)
    msg = refused(C.with_value(BATCH, field, loc, value), field)
    assert str(loc) in msg


@FUZZ
@given(field=st.sampled_from(C.MASKED_FLOAT_FIELDS), pick=st.integers(0, 10**6), value=NON_FINITE)
def test_non_finite_masked_entry_is_refused_too(field, pick, value):
    # validate is strict (masks, not NaNs); the judges accept these (tests/*/test_entry_checks.py)
    loc = C.pick_entry(~C.real_mask(BATCH, field), pick)
    msg = refused(C.with_value(BATCH, field, loc, value), field)
    assert "masked" in msg


@FUZZ
@given(
    field=st.sampled_from(C.POSITIVE_FIELDS),
    pick=st.integers(0, 10**6),
    value=st.sampled_from([0.0, -1e-3, -5.0]),
)
def test_non_positive_size_is_named(field, pick, value):
    refused(
        C.with_value(BATCH, field, C.pick_entry(C.positive_mask(BATCH, field), pick), value), field
    )


@FUZZ
@given(field=st.sampled_from(list(FIELDS)))
def test_wrong_dtype_is_named(field):
    refused(C.with_dtype(BATCH, field), field)


@FUZZ
@given(field=st.sampled_from(list(FIELDS)), extra=st.booleans(), pick=st.integers(0, 10**6))
def test_wrong_shape_is_named(field, extra, pick):
    refused(C.with_rank(BATCH, field, extra), field)
    axes = C.size_axes(field)
    refused(C.with_axis_size(BATCH, field, axes[pick % len(axes)]), field)


@FUZZ
@given(
    field=st.sampled_from(C.INDEX_FIELDS),
    pick=st.integers(0, 10**6),
    offset=st.sampled_from([0, 1, 7, -3, -100]),
)
def test_out_of_range_lane_index_is_named(field, pick, offset):
    refused(C.with_bad_lane_index(BATCH, field, pick, offset), field)


@FUZZ
@given(dt=st.sampled_from([0.0, -0.1, math.nan, math.inf, -math.inf]))
def test_bad_dt_is_named(dt):
    refused(BATCH.replace(dt=dt), "dt")


@FUZZ
@given(t_now=st.sampled_from([-1, -10, 61, 62, 1000]))
def test_t_now_out_of_range_is_named(t_now):
    refused(BATCH.replace(t_now=t_now), "t_now")
