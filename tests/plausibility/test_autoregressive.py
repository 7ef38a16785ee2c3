"""Autoregressive model specifics: teacher forcing agrees with step-by-step evaluation."""

import torch

from marl_edit.plausibility.base import gaussian_nll
from marl_edit.plausibility.testing import tiny, traffic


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
            total += gaussian_nll(d[:, None], mean[:, None], std[:, None], torch.ones(3, 1))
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
