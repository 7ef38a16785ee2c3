"""ROC AUC (Mann-Whitney U) and the trajectory corruptions used by the evaluation tool."""

import math

import pytest
import torch

from marl_edit.plausibility.evaluation import (
    max_change,
    reverse,
    roc_auc,
    speed_up,
    teleport,
    zigzag,
)
from marl_edit.plausibility.features import extract
from marl_edit.sources.synthetic import AgentSpec, make_scenario, straight_road
from marl_edit.testing.plausibility import transform


def test_roc_auc_known_answers():
    assert roc_auc(torch.tensor([3.0, 4.0]), torch.tensor([1.0, 2.0])) == 1.0
    assert roc_auc(torch.tensor([1.0, 2.0]), torch.tensor([3.0, 4.0])) == 0.0
    assert roc_auc(torch.tensor([1.0]), torch.tensor([1.0])) == 0.5
    # pos {2, 4} vs neg {1, 3}: pairs won 2>1, 4>1, 4>3 -> 3 of 4
    assert roc_auc(torch.tensor([2.0, 4.0]), torch.tensor([1.0, 3.0])) == 0.75
    # ties count one half: pos {1, 2} vs neg {1}: 0.5 + 1 -> 0.75
    assert roc_auc(torch.tensor([1.0, 2.0]), torch.tensor([1.0])) == 0.75
    with pytest.raises(ValueError):
        roc_auc(torch.tensor([]), torch.tensor([1.0]))


def test_roc_auc_matches_pairwise_count():
    g = torch.Generator().manual_seed(0)
    pos = torch.randint(0, 20, (200,), generator=g).float()
    neg = torch.randint(0, 15, (150,), generator=g).float()
    want = ((pos[:, None] > neg[None]).double() + 0.5 * (pos[:, None] == neg[None]).double()).mean()
    assert abs(roc_auc(pos, neg) - float(want)) < 1e-12


def car(angle=0.0):
    sc = make_scenario(
        [AgentSpec(0.0, 0.0, speed=10.0)], straight_road(1), steps=61, t_now=10, dtype=torch.float64
    )
    return transform(sc, angle, (50.0, 20.0))


@pytest.mark.parametrize("angle", [0.0, 2.0])
def test_corruptions_in_the_agent_frame(angle):
    sc = car(angle)
    local = lambda s: extract(s, 0).future[0]  # noqa: E731
    base = local(sc)
    g = torch.Generator().manual_seed(0)
    tp = local(teleport(sc, 0, 3.0, generator=g)) - base
    jumped = tp.norm(dim=-1)
    assert set(round(v, 6) for v in jumped.tolist()) <= {0.0, 3.0} and jumped[-1] == 3.0
    zz = local(zigzag(sc)) - base
    torch.testing.assert_close(zz[:, 0], torch.zeros(50, dtype=torch.float64), atol=1e-9, rtol=0)
    tau = torch.arange(1, 51, dtype=torch.float64) * 0.1
    torch.testing.assert_close(zz[:, 1], torch.sin(2 * math.pi * tau), atol=1e-9, rtol=0)
    torch.testing.assert_close(local(speed_up(sc, 0, 1.8)), base * 1.8)
    torch.testing.assert_close(
        local(reverse(sc)), base * torch.tensor([-1.0, 1.0], dtype=torch.float64)
    )
    # speed recomputed from the path; history untouched
    fast = speed_up(sc, 0, 1.8)
    torch.testing.assert_close(
        fast.agent_speed[0, 0, 11:], torch.full((50,), 18.0, dtype=torch.float64)
    )
    torch.testing.assert_close(fast.agent_xy[0, 0, :11], sc.agent_xy[0, 0, :11])
    assert abs(max_change(sc, fast)[0].item() - 40.0) < 1e-9  # 0.8 x 50 m
