"""Fixed-edge histograms, JSON edges, Jensen-Shannon divergence, kinematic realism."""

import json
import math

import numpy as np
import pytest
import scipy.spatial.distance
import torch

from marl_edit.metrics.histogram import (
    HistogramEdges,
    HistogramEdgesError,
    fit_edges,
    fit_motion_edges,
    histogram,
    histogram_counts,
    js_divergence,
    motion_histograms,
    motion_jsd,
)

DT = 0.1


# ----------------------------------------------------------------------------- edges
def test_fit_edges_spans_quantiles_of_valid_values():
    values = torch.arange(1001, dtype=torch.float32)
    valid = torch.ones(1001, dtype=torch.bool)
    values[-1], valid[-1] = 1e9, False  # masked outlier must not move the edges
    e = fit_edges(values, valid, n_bins=10, quantile_range=(0.1, 0.9))
    assert e.shape == (11,) and e.dtype == torch.float64
    # valid values 0..999, linear-interpolated quantiles: 0.1 * 999 and 0.9 * 999
    assert float(e[0]) == pytest.approx(99.9) and float(e[-1]) == pytest.approx(899.1)
    assert (e[1:] > e[:-1]).all()


def test_fit_edges_constant_and_empty():
    e = fit_edges(torch.full((5,), 2.0), torch.ones(5, dtype=torch.bool), n_bins=4)
    assert (e[1:] > e[:-1]).all() and e[0] < 2.0 < e[-1]
    with pytest.raises(ValueError, match="no valid"):
        fit_edges(torch.zeros(5), torch.zeros(5, dtype=torch.bool))
    with pytest.raises(ValueError, match="quantile_range"):
        fit_edges(torch.zeros(5), torch.ones(5, dtype=torch.bool), quantile_range=(0.9, 0.1))


# ----------------------------------------------------------------------------- histograms
def test_histogram_hand_case_and_end_bins():
    edges = torch.tensor([0.0, 1.0, 2.0, 3.0])
    values = torch.tensor([-5.0, 0.0, 0.5, 1.0, 2.5, 3.0, 99.0, 1.5])
    valid = torch.tensor([True, True, True, True, True, True, True, False])
    # bin 0: -5 (clamped), 0, 0.5; bin 1: 1.0; bin 2: 2.5, 3.0 (right edge), 99 (clamped).
    torch.testing.assert_close(
        histogram_counts(values, valid, edges), torch.tensor([3.0, 1.0, 3.0], dtype=torch.float64)
    )
    p = histogram(values, valid, edges)
    assert float(p.sum()) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="no valid"):
        histogram(values, torch.zeros_like(valid), edges)


def test_histogram_pools_leading_axes():
    g = torch.Generator().manual_seed(0)
    values = torch.randn(4, 5, 6, generator=g)
    valid = torch.rand(4, 5, 6, generator=g) > 0.3
    edges = torch.linspace(-2, 2, 9)
    np_counts, _ = np.histogram(values[valid].clamp(-2, 2).numpy(), bins=edges.numpy())
    torch.testing.assert_close(
        histogram_counts(values, valid, edges), torch.as_tensor(np_counts, dtype=torch.float64)
    )


# ----------------------------------------------------------------------------- JSD
def test_jsd_identity_disjoint_symmetry():
    p = torch.tensor([0.2, 0.3, 0.5, 0.0])
    assert float(js_divergence(p, p)) == pytest.approx(0.0, abs=1e-12)
    a = torch.tensor([0.5, 0.5, 0.0, 0.0])
    b = torch.tensor([0.0, 0.0, 0.25, 0.75])
    assert float(js_divergence(a, b)) == pytest.approx(1.0, abs=1e-12)
    q = torch.tensor([0.1, 0.1, 0.1, 0.7])
    assert float(js_divergence(p, q)) == pytest.approx(float(js_divergence(q, p)), abs=1e-15)


def test_jsd_hand_case():
    # M = (3/4, 1/4); KL(P||M) = log2(4/3); KL(Q||M) = 1/2 log2(2/3) + 1/2 log2(2).
    expect = 0.5 * math.log2(4 / 3) + 0.5 * (0.5 * math.log2(2 / 3) + 0.5)
    got = js_divergence(torch.tensor([1.0, 0.0]), torch.tensor([0.5, 0.5]))
    assert float(got) == pytest.approx(expect, abs=1e-12)
    assert expect == pytest.approx(0.3112781, abs=1e-7)


def test_jsd_random_batched_in_unit_interval_and_matches_scipy():
    g = torch.Generator().manual_seed(0)
    p = torch.rand(64, 10, generator=g) * (torch.rand(64, 10, generator=g) > 0.3)
    q = torch.rand(64, 10, generator=g) * (torch.rand(64, 10, generator=g) > 0.3)
    p[:, 0] += 1e-3
    q[:, 1] += 1e-3  # every row has positive mass
    jsd = js_divergence(p, q)  # un-normalised weights are normalised
    assert jsd.shape == (64,)
    assert ((jsd >= 0) & (jsd <= 1)).all()
    ref = [
        scipy.spatial.distance.jensenshannon(a, b, base=2) ** 2
        for a, b in zip(p.numpy(), q.numpy(), strict=True)
    ]
    np.testing.assert_allclose(jsd.numpy(), ref, atol=1e-6)


def test_jsd_rejects_bad_input():
    with pytest.raises(ValueError, match="sums to 0"):
        js_divergence(torch.zeros(3), torch.ones(3))
    with pytest.raises(ValueError, match="negative"):
        js_divergence(torch.tensor([-1.0, 2.0]), torch.ones(2))
    with pytest.raises(ValueError, match="bins"):
        js_divergence(torch.ones(2), torch.ones(3))


# ----------------------------------------------------------------------------- JSON
def edges_fixture():
    return HistogramEdges(
        edges={
            "speed": torch.linspace(0, 30, 4, dtype=torch.float64),
            "accel": torch.tensor([-3.0, 0.0, 3.0], dtype=torch.float64),
        },
        fitted_on="unit test",
        quantile_range=(0.01, 0.99),
    )


def test_edges_json_roundtrip(tmp_path):
    e = edges_fixture()
    back = HistogramEdges.from_json(e.to_json())
    assert back.fitted_on == "unit test" and back.quantile_range == (0.01, 0.99)
    assert back.names == ("speed", "accel")
    torch.testing.assert_close(back["speed"], e["speed"])
    path = tmp_path / "edges.json"
    e.save(path)
    torch.testing.assert_close(HistogramEdges.load(path)["accel"], e["accel"])
    with pytest.raises(KeyError, match="jerk"):
        e["jerk"]


@pytest.mark.parametrize(
    "mutate, field",
    [
        (lambda d: d["edges"].__setitem__("speed", [0.0, 2.0, 1.0]), "edges.speed"),
        (lambda d: d["edges"].__setitem__("accel", ["a", 1.0]), "edges.accel"),
        (lambda d: d["edges"].__setitem__("accel", [1.0]), "edges.accel"),
        (lambda d: d.__setitem__("format", "other"), "format"),
        (lambda d: d.__setitem__("version", 99), "version"),
        (lambda d: d.__setitem__("edges", []), "edges"),
        (lambda d: d.__setitem__("quantile_range", [0.1]), "quantile_range"),
    ],
)
def test_malformed_json_names_file_and_field(tmp_path, mutate, field):
    d = edges_fixture().to_dict()
    mutate(d)
    path = tmp_path / "bad_edges.json"
    path.write_text(json.dumps(d))
    with pytest.raises(HistogramEdgesError) as err:
        HistogramEdges.load(path)
    assert "bad_edges.json" in str(err.value) and f"'{field}'" in str(err.value)


def test_unparsable_and_missing_file(tmp_path):
    path = tmp_path / "broken.json"
    path.write_text("{not json")
    with pytest.raises(HistogramEdgesError, match="broken.json"):
        HistogramEdges.load(path)
    with pytest.raises(HistogramEdgesError, match="missing.json"):
        HistogramEdges.load(tmp_path / "missing.json")


# ----------------------------------------------------------------------------- kinematic realism
def tracks(speed_scale=1.0, seed=0, B=8, T=60):
    """Smooth random tracks: speed ~ 10 m/s, gentle accelerations."""
    g = torch.Generator().manual_seed(seed)
    t = torch.arange(T, dtype=torch.float64) * DT
    v0 = 8 + 4 * torch.rand(B, 1, generator=g, dtype=torch.float64)
    a = torch.randn(B, 1, generator=g, dtype=torch.float64)
    j = 0.3 * torch.randn(B, 1, generator=g, dtype=torch.float64)
    s = speed_scale * (v0 * t + a * t**2 / 2 + j * t**3 / 6)
    xy = torch.stack([1000 + s, torch.full_like(s, 500.0)], -1).float()
    return xy, torch.ones(B, T, dtype=torch.bool)


def test_motion_jsd_same_data_is_zero_and_shift_is_positive():
    xy, valid = tracks()
    edges = fit_motion_edges(xy, valid, DT, n_bins=20, fitted_on="tracks(seed=0)")
    assert edges.names == ("speed", "accel", "jerk")
    probs = motion_histograms(xy, valid, DT, edges)
    assert {k: v.shape for k, v in probs.items()} == {k: (20,) for k in edges.names}
    same = motion_jsd(xy, valid, xy, valid, DT, edges)
    assert same == pytest.approx({"speed": 0.0, "accel": 0.0, "jerk": 0.0}, abs=1e-12)
    fast_xy, fast_valid = tracks(speed_scale=2.0)
    diff = motion_jsd(xy, valid, fast_xy, fast_valid, DT, edges)
    assert all(0.0 <= v <= 1.0 for v in diff.values())
    assert diff["speed"] > 0.5


def test_motion_histograms_needs_long_enough_tracks():
    xy, valid = tracks()
    edges = fit_motion_edges(xy, valid, DT)
    with pytest.raises(ValueError, match="jerk"):
        motion_histograms(xy[:, :13], valid[:, :13], DT, edges)
