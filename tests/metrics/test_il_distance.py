"""``l2_to_il``: mean L2 distance to the imitation planner's trajectory, on hand-computed cases."""

import math

import pytest
import torch

from marl_edit.metrics import get, l2_to_reference


def test_hand_computed_mean_distance():
    # distances 0, 5 (3-4-5), 1 -> mean 2
    traj = torch.tensor([[[0.0, 0.0], [3.0, 4.0], [1.0, 0.0]]])
    ref = torch.zeros_like(traj)
    value, valid = l2_to_reference(traj, ref, torch.ones(1, 3, dtype=torch.bool))
    assert valid.tolist() == [True] and value.item() == pytest.approx(2.0)


def test_registered_by_name():
    assert get("l2_to_il") is l2_to_reference


def test_masked_steps_do_not_count():
    traj = torch.tensor([[[3.0, 4.0], [100.0, 0.0]], [[1.0, 0.0], [0.0, 2.0]]])
    ref = torch.zeros_like(traj)
    valid = torch.tensor([[True, False], [False, False]])
    value, ok = l2_to_reference(traj, ref, valid)
    assert value[0].item() == pytest.approx(5.0)
    assert ok.tolist() == [True, False] and value[1].item() == 0.0


def test_nan_and_inf_drop_the_step_not_the_value():
    traj = torch.tensor([[[3.0, 4.0], [math.nan, 0.0], [0.0, 1.0]]])
    ref = torch.tensor([[[0.0, 0.0], [0.0, 0.0], [0.0, math.inf]]])
    value, ok = l2_to_reference(traj, ref, torch.ones(1, 3, dtype=torch.bool))
    assert torch.isfinite(value).all() and ok.item() and value.item() == pytest.approx(5.0)


def test_batch_shape_dtype_and_far_origin_precision():
    traj = torch.full((2, 3, 4, 2), 1.0e6, dtype=torch.float32)
    ref = traj.clone()
    ref[..., 1] += 0.5
    value, ok = l2_to_reference(traj, ref, torch.ones(2, 3, 4, dtype=torch.bool))
    assert value.shape == (2, 3) and value.dtype == torch.float32 and ok.all()
    assert torch.allclose(value, torch.full((2, 3), 0.5))


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match="need traj, reference"):
        l2_to_reference(
            torch.zeros(1, 3, 2), torch.zeros(1, 4, 2), torch.ones(1, 3, dtype=torch.bool)
        )
