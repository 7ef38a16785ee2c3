"""The piecewise K-bin reward normaliser."""

import json

import pytest
import torch

from marl_edit.plausibility.normalizer import NormalizerError, PiecewiseNormalizer
from marl_edit.testing.plausibility import tiny


def fitted(k=10):
    scores = torch.randn(5000, generator=torch.Generator().manual_seed(0)) ** 2 * 30 - 100
    return PiecewiseNormalizer.fit(scores, n_bins=k, fitted_on="test scores")


def test_monotone_bounded_clipped():
    n = fitted()
    s = torch.linspace(float(n.edges[0]) - 50, float(n.edges[-1]) + 50, 20001, dtype=torch.float64)
    r = n(s)
    assert (r[1:] <= r[:-1]).all()
    assert r.min() >= 0 and r.max() <= 1
    assert r[0] == 1 and r[-1] == 0
    inside = (s > n.edges[0]) & (s < n.edges[-1])
    assert (r[1:][inside[1:] & inside[:-1]] < r[:-1][inside[1:] & inside[:-1]]).all()


def test_continuous_at_edges_and_levels():
    n = fitted()
    for k, e in enumerate(n.edges.tolist()):
        eps = 1e-7 * (1 + abs(e))
        lo, at, hi = n(torch.tensor([e - eps, e, e + eps], dtype=torch.float64)).tolist()
        assert abs(lo - at) < 1e-5 and abs(hi - at) < 1e-5
        assert at == pytest.approx(n.levels[k].item())


def test_equal_mass_bins_on_the_fitting_data():
    scores = torch.rand(20000, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    n = PiecewiseNormalizer.fit(scores, n_bins=4, quantile_range=(0.0, 1.0))
    # uniform scores: reward ~ 1 - CDF = 1 - s
    s = torch.tensor([0.1, 0.5, 0.9], dtype=torch.float64)
    torch.testing.assert_close(n(s), 1 - s, atol=0.02, rtol=0)


def test_ties_still_give_strictly_increasing_edges():
    n = PiecewiseNormalizer.fit(torch.tensor([1.0] * 50 + [2.0]), n_bins=5)
    assert (n.edges[1:] > n.edges[:-1]).all()


def test_json_round_trip(tmp_path):
    n = fitted()
    path = tmp_path / "norm.json"
    n.save(path)
    m = PiecewiseNormalizer.load(path)
    torch.testing.assert_close(m.edges, n.edges)
    torch.testing.assert_close(m.levels, n.levels)
    assert m.fitted_on == "test scores"


def test_round_trip_inside_a_model_file(tmp_path):
    from marl_edit.plausibility import load_model

    model = tiny("cvae")
    model.normalizer = fitted()
    path = model.save(tmp_path / "m.pt")
    loaded = load_model(path)
    s = torch.linspace(-120, 200, 33)
    torch.testing.assert_close(loaded.normalizer(s), model.normalizer(s))


def test_malformed_json_names_file_and_field(tmp_path):
    d = fitted().to_dict()
    d["edges"] = d["edges"][::-1]
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(d))
    with pytest.raises(NormalizerError, match=r"bad\.json.*'edges'"):
        PiecewiseNormalizer.load(path)
    d = fitted().to_dict()
    d["levels"] = d["levels"][:-1]
    path.write_text(json.dumps(d))
    with pytest.raises(NormalizerError, match=r"bad\.json.*'levels'"):
        PiecewiseNormalizer.load(path)
    path.write_text("{not json")
    with pytest.raises(NormalizerError, match=r"bad\.json.*JSON"):
        PiecewiseNormalizer.load(path)
