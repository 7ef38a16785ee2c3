"""Autoregressive model specifics: teacher forcing agrees with step-by-step evaluation."""

import torch

from marl_edit.plausibility.autoregressive import split_normal_nll, split_normal_quantile, step_nll
from marl_edit.testing.plausibility import tiny, traffic


def test_teacher_forced_score_equals_step_by_step_nll():
    m = tiny("ar")
    sc = traffic(3)
    f = m.features(sc, 0)
    with torch.no_grad():
        score = m.score_features(f)
        # feed the observed displacements one step at a time as the sampler does
        c = m.encoder(f)
        h = torch.tanh(m.init(c))[None]
        prev, pos = f.last_disp, torch.zeros_like(f.last_disp)
        ok = torch.ones(3, 1, dtype=torch.bool)
        total = torch.zeros(3)
        for t in range(m.horizon):
            o, h = m.gru(m._inputs(prev[:, None], ok, pos[:, None], torch.full((1,), t)), h)
            mean, std = m._head(o[:, 0], c, prev)
            d = f.disp[:, t]
            total += step_nll(d, mean, std)
            prev, pos = d, pos + d
    torch.testing.assert_close(score, total, rtol=1e-4, atol=1e-3)


def test_noise_input_controls_the_sample():
    m = tiny("ar")
    sc = traffic(2)
    z = torch.zeros(2, m.horizon, 2)
    with torch.no_grad():
        a = m.sample(sc, 0, z=z)
        b = m.sample(sc, 0, z=z, generator=torch.Generator().manual_seed(1))
        c = m.sample(sc, 0, z=z + 0.5)
    torch.testing.assert_close(a, b)
    assert not torch.allclose(a, c)


def test_split_normal_is_a_density_and_its_quantile_inverts_the_cdf():
    x = torch.linspace(-4.0, 8.0, 240001, dtype=torch.float64)
    mu, lo, hi = torch.tensor(0.3, dtype=torch.float64), 0.1, 0.7
    p = torch.exp(-split_normal_nll(x, mu, torch.tensor(lo), torch.tensor(hi)))
    torch.testing.assert_close(torch.trapz(p, x), torch.tensor(1.0, dtype=torch.float64))
    u = torch.tensor([0.05, 0.125, 0.5, 0.9], dtype=torch.float64)
    q = split_normal_quantile(u, mu, torch.tensor(lo), torch.tensor(hi))
    cdf = torch.stack([torch.trapz(p[x <= v], x[x <= v]) for v in q])
    torch.testing.assert_close(cdf, u, atol=1e-4, rtol=0)


def test_driving_backwards_costs_at_least_the_capped_back_std():
    m = tiny("ar")
    f = m.features(traffic(2), 0)
    with torch.no_grad():
        mean, std = m._teacher_forced(f)
    assert bool((mean[..., 0] >= 0).all())
    assert bool((std[..., 0] <= m.config.max_back_std + 1e-6).all())
