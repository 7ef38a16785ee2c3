"""score / sample / reward check their input on entry; fuzzed corruptions are refused by name."""

import functools
import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from marl_edit.errors import InputError, MarlEditError
from marl_edit.plausibility import PiecewiseNormalizer, PlausibilityError, load_default
from marl_edit.plausibility.base import displacements_to_states
from marl_edit.plausibility.normalizer import NormalizerError
from marl_edit.scenario.scenario import FIELDS
from marl_edit.testing import corruption as C
from marl_edit.testing.plausibility import tiny
from marl_edit.testing.syncs import count_host_syncs

BATCH = C.ragged_batch(torch.float64)
FUZZ = settings(derandomize=True, max_examples=30, deadline=None)
NON_FINITE = st.sampled_from([math.nan, math.inf, -math.inf])
KINDS = ["cvae", "ar"]


@functools.cache
def model(kind: str = "cvae"):
    """A tiny untrained model with a normaliser, so that reward runs too."""
    m = tiny(kind)
    with torch.no_grad():
        scores = m.score(BATCH, 0).float()
    m.normalizer = PiecewiseNormalizer.fit(torch.cat([scores, scores + 1.0]), n_bins=2)
    return m


@functools.cache
def shipped():
    return load_default("cvae")


def refused(call, name: str) -> str:
    with pytest.raises(InputError) as e:
        with torch.no_grad():
            call()
    msg = str(e.value)
    assert f"'{name}'" in msg, msg
    return msg


def judges(m, sc, agent=1):
    """Every public entry point of a model on (sc, agent)."""
    return (
        lambda: m.score(sc, agent),
        lambda: m.reward(sc, agent),
        lambda: m.sample(sc, agent, generator=torch.Generator().manual_seed(0)),
    )


# ------------------------------------------------------------------ the motivating failures
@pytest.mark.parametrize("kind", KINDS)
def test_nan_in_a_valid_entry_is_refused_not_scored(kind):
    m = model(kind)
    for field, loc in (
        ("agent_xy", (0, 1, 30, 1)),  # the target's future
        ("agent_speed", (0, 1, 5)),  # its history
        ("agent_yaw", (1, 0, 20)),  # another agent (agent 0 of scenario 1)
        ("lane_xy", (2, 1, 2, 0)),
        ("lane_width", (0, 2)),
        ("agent_size", (0, 3, 1)),
    ):
        sc = C.with_value(BATCH, field, loc, math.nan)
        for call in judges(m, sc):
            msg = refused(call, field)
            assert str(loc) in msg and type(m).__name__ in msg


@pytest.mark.parametrize("kind", KINDS)
def test_masked_nan_gives_the_clean_scores(kind):
    m = model(kind)
    with torch.no_grad():
        clean, clean_r = m.score(BATCH, 1), m.reward(BATCH, 1)
        for field in C.MASKED_FLOAT_FIELDS:
            idx = C.entries(~C.real_mask(BATCH, field))
            sc = BATCH
            for loc in idx[:: max(1, len(idx) // 7)].tolist():
                sc = C.with_value(sc, field, tuple(loc), math.nan)
            s, r = m.score(sc, 1), m.reward(sc, 1)
            assert torch.isfinite(s).all() and torch.isfinite(r).all(), field
            torch.testing.assert_close(s, clean)
            torch.testing.assert_close(r, clean_r)
            g = torch.Generator().manual_seed(0)
            assert torch.isfinite(m.sample(sc, 1, generator=g)).all(), field


@pytest.mark.parametrize("agent", [-1, 4, 10, torch.tensor([0, 4, 1]), torch.tensor([-1])])
def test_agent_index_out_of_range(agent):
    for call in judges(model(), BATCH, agent):
        refused(call, "agent_index")


def test_agent_index_of_wrong_type_or_shape():
    for agent in (1.0, True, torch.tensor([1.0, 1.0, 1.0]), torch.tensor([1, 1]), None):
        for call in judges(model(), BATCH, agent):
            refused(call, "agent_index")
    with torch.no_grad():
        mixed = model().score(BATCH, torch.tensor([1, 2, 0]))
    assert mixed.shape == (3,) and torch.isfinite(mixed).all()


def test_empty_batch_and_bad_dt():
    for call in judges(model(), BATCH.index([])):
        with pytest.raises(InputError, match=r"empty \(B = 0\)"):
            call()
    for dt in (0.0, -0.1, math.nan, math.inf):
        for call in judges(model(), BATCH.replace(dt=dt)):
            refused(call, "dt")


def test_sample_checks_generator_seed_and_z():
    m = model()
    with torch.no_grad():
        a = m.sample(BATCH, 1, seed=5)
        b = m.sample(BATCH, 1, generator=torch.Generator().manual_seed(5))
    torch.testing.assert_close(a, b)
    for seed in (-1, 2**64, math.nan, 1.5, True, "3"):
        refused(lambda seed=seed: m.sample(BATCH, 1, seed=seed), "seed")
    for gen in (math.nan, 3, "g"):
        refused(lambda gen=gen: m.sample(BATCH, 1, generator=gen), "generator")
    refused(lambda: m.sample(BATCH, 1, generator=torch.Generator(), seed=1), "seed")
    z = torch.zeros(3, m.config.z_dim)
    with torch.no_grad():
        assert torch.isfinite(m.sample(BATCH, 1, z=z)).all()
    refused(lambda: m.sample(BATCH, 1, z=z[:2]), "z")
    refused(lambda: m.sample(BATCH, 1, z=z.long()), "z")
    z[2, 1] = math.nan
    assert "(2, 1)" in refused(lambda: m.sample(BATCH, 1, z=z), "z")
    ar = model("ar")
    refused(lambda: ar.sample(BATCH, 1, z=torch.zeros(3, 2)), "z")


@pytest.mark.parametrize("kind", KINDS)
def test_entry_checks_read_the_host_once(kind):
    m = model(kind)
    agent, z = torch.tensor([1, 1, 2]), torch.zeros(m.z_shape(3))

    def bare_sample():
        f = m.features(BATCH, agent)
        return displacements_to_states(m.sample_features(f, z=z), f.origin, f.dt)

    with torch.no_grad():
        for checked, bare in (
            (lambda: m.score(BATCH, agent), lambda: m.score_features(m.features(BATCH, agent))),
            (
                lambda: m.reward(BATCH, agent),
                lambda: m.normalizer(m.score_features(m.features(BATCH, agent))),
            ),
            (lambda: m.sample(BATCH, agent, z=z), bare_sample),
        ):
            with count_host_syncs() as n_bare:
                bare()
            with count_host_syncs() as n:
                checked()
            assert n[0] == n_bare[0] + 1


def test_reward_without_normaliser_and_error_bases():
    m = tiny("cvae")
    with pytest.raises(PlausibilityError, match="no normaliser"):
        m.reward(BATCH, 1)
    assert issubclass(PlausibilityError, MarlEditError)
    assert issubclass(NormalizerError, MarlEditError)


def test_shipped_model_checks_too():
    m = shipped()
    with torch.no_grad():
        r = m.reward(BATCH, 1)
    assert torch.isfinite(r).all() and ((r >= 0) & (r <= 1)).all()
    refused(
        lambda: m.reward(C.with_value(BATCH, "agent_xy", (2, 1, 40, 0), math.inf), 1), "agent_xy"
    )


# ------------------------------------------------------------------------------- fuzzing
@FUZZ
@given(
    kind=st.sampled_from(KINDS),
    field=st.sampled_from(C.MASKED_FLOAT_FIELDS),
    pick=st.integers(0, 10**6),
    value=NON_FINITE,
)
def test_fuzz_non_finite_real_entry_is_named(kind, field, pick, value):
    loc = C.pick_entry(C.real_mask(BATCH, field), pick)
    sc = C.with_value(BATCH, field, loc, value)
    msg = refused(lambda: model(kind).score(sc, 1), field)
    assert str(loc) in msg
    refused(lambda: model(kind).reward(sc, 1), field)


@FUZZ
@given(
    kind=st.sampled_from(KINDS),
    field=st.sampled_from(C.MASKED_FLOAT_FIELDS),
    pick=st.integers(0, 10**6),
    value=NON_FINITE,
    agent=st.integers(0, 2),
)
def test_fuzz_non_finite_masked_entry_gives_finite_scores(kind, field, pick, value, agent):
    sc = C.with_value(BATCH, field, C.pick_entry(~C.real_mask(BATCH, field), pick), value)
    m = model(kind)
    with torch.no_grad():
        s, r = m.score(sc, agent), m.reward(sc, agent)
        torch.testing.assert_close(s, m.score(BATCH, agent))
    assert torch.isfinite(r).all() and ((r >= 0) & (r <= 1)).all()


@FUZZ
@given(
    field=st.sampled_from(C.POSITIVE_FIELDS),
    pick=st.integers(0, 10**6),
    value=st.sampled_from([0.0, -1e-3, -5.0]),
)
def test_fuzz_non_positive_size_is_named(field, pick, value):
    sc = C.with_value(BATCH, field, C.pick_entry(C.positive_mask(BATCH, field), pick), value)
    refused(lambda: model().score(sc, 1), field)


@FUZZ
@given(field=st.sampled_from(list(FIELDS)), extra=st.booleans(), pick=st.integers(0, 10**6))
def test_fuzz_wrong_dtype_or_shape_is_named(field, extra, pick):
    m = model()
    refused(lambda: m.score(C.with_dtype(BATCH, field), 1), field)
    refused(lambda: m.reward(C.with_rank(BATCH, field, extra), 1), field)
    axes = C.size_axes(field)
    refused(lambda: m.score(C.with_axis_size(BATCH, field, axes[pick % len(axes)]), 1), field)


@FUZZ
@given(
    field=st.sampled_from(C.INDEX_FIELDS),
    pick=st.integers(0, 10**6),
    offset=st.sampled_from([0, 1, 7, -3, -100]),
)
def test_fuzz_out_of_range_lane_index_is_named(field, pick, offset):
    bad = C.with_bad_lane_index(BATCH, field, pick, offset)
    refused(lambda: model().score(bad, 1), field)


@FUZZ
@given(
    dt=st.sampled_from([0.0, -0.1, math.nan, math.inf]),
    t_now=st.sampled_from([-1, 61, 100]),
)
def test_fuzz_bad_dt_or_t_now_is_named(dt, t_now):
    refused(lambda: model().score(BATCH.replace(dt=dt), 1), "dt")
    refused(lambda: model().sample(BATCH.replace(t_now=t_now), 1, seed=0), "t_now")


@FUZZ
@given(field=st.sampled_from(C.MASKED_FLOAT_FIELDS), pick=st.integers(0, 10**6))
def test_fuzz_shipped_model_refuses_by_name(field, pick):
    sc = C.with_value(BATCH, field, C.pick_entry(C.real_mask(BATCH, field), pick), math.nan)
    refused(lambda: shipped().reward(sc, 1), field)
