"""ADE / FDE; also the collision rate and the metric registry (small, no files of their own)."""

import pytest
import torch

import marl_edit.metrics as metrics
from marl_edit.metrics import registry
from marl_edit.metrics.collision_rate import collision_rate, scenario_collided
from marl_edit.metrics.displacement import ade, fde, pointwise_l2


def track(T=20, dtype=torch.float64):
    t = torch.arange(T, dtype=torch.float64) * 0.1
    return torch.stack([1000 + 10 * t, 500 + 0.5 * t**2], -1).to(dtype)


# ----------------------------------------------------------------------------- displacement
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_self_is_zero_and_offset_is_five(dtype):
    a = track(dtype=dtype)
    valid = torch.ones(a.shape[0], dtype=torch.bool)
    for fn in (ade, fde):
        value, ok = fn(a, a, valid)
        assert ok and float(value) == 0.0
        value, ok = fn(a, a + torch.tensor([3.0, 4.0], dtype=dtype), valid)
        assert ok and value.dtype == dtype and float(value) == pytest.approx(5.0, abs=1e-4)


def test_masks_respected():
    a = track(T=10)
    b = a.clone()
    b[:, 0] += torch.arange(10, dtype=torch.float64)  # error at step t is t metres
    valid = torch.ones(10, dtype=torch.bool)
    valid[[0, 7, 8, 9]] = False
    b[9] = float("nan")  # garbage under the mask must not leak
    d, m = pointwise_l2(a, b, valid)
    assert torch.equal(m, valid) and (d[~valid] == 0).all()
    value, ok = ade(a, b, valid)
    assert ok and float(value) == pytest.approx((1 + 2 + 3 + 4 + 5 + 6) / 6)
    value, ok = fde(a, b, valid)
    assert ok and float(value) == pytest.approx(6.0)  # last valid step is t = 6


def test_batched_and_all_invalid():
    a = track(T=8)[None, None].expand(2, 3, 8, 2).clone()
    b = a + torch.tensor([3.0, 4.0], dtype=torch.float64)
    valid = torch.ones(2, 3, 8, dtype=torch.bool)
    valid[1, 2] = False
    for fn in (ade, fde):
        value, ok = fn(a, b, valid)
        assert value.shape == ok.shape == (2, 3)
        assert not ok[1, 2] and float(value[1, 2]) == 0.0
        torch.testing.assert_close(value[ok], torch.full((5,), 5.0, dtype=torch.float64))


def test_displacement_bad_shapes():
    with pytest.raises(ValueError, match="need a, b"):
        ade(torch.zeros(5, 2), torch.zeros(4, 2), torch.ones(5, dtype=torch.bool))


# ----------------------------------------------------------------------------- collision rate
def test_collision_rate_hand_case():
    collided = torch.tensor([True, False, True, True, False])
    valid = torch.tensor([True, True, True, False, True])
    rate, count = collision_rate(collided, valid)
    assert int(count) == 2 and float(rate) == pytest.approx(0.5)
    with pytest.raises(ValueError, match="no valid"):
        collision_rate(collided, torch.zeros_like(valid))


def test_scenario_collided_from_step_flags():
    flags = torch.tensor([[False, True, False], [False, False, False], [True, False, False]])
    step_valid = torch.tensor([[True, True, True], [True, True, False], [False, False, False]])
    collided, ok = scenario_collided(flags, step_valid)
    assert collided.tolist() == [True, False, False]  # scenario 2: flag only on an invalid step
    assert ok.tolist() == [True, True, False]
    rate, count = collision_rate(collided, ok)
    assert int(count) == 1 and float(rate) == pytest.approx(0.5)
    assert scenario_collided(flags)[0].tolist() == [True, False, True]


# ----------------------------------------------------------------------------- registry
def test_registry_lookup():
    expected = {"ade", "fde", "collision_rate", "js_divergence", "motion_jsd", "rule_violations"}
    assert expected <= set(metrics.names())
    assert list(metrics.names()) == sorted(metrics.names())
    assert registry.get("ade") is ade
    with pytest.raises(KeyError) as err:
        registry.get("no_such_metric")
    msg = str(err.value)
    assert "no_such_metric" in msg and "ade" in msg and "collision_rate" in msg


def test_register_rejects_a_second_callable_under_a_taken_name():
    with pytest.raises(ValueError, match="already registered"):
        registry.register("ade")(lambda a, b, valid: None)
    assert registry.get("ade") is ade
