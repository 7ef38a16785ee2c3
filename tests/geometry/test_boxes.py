"""Oriented boxes and the swept-box broad phase."""

import torch

from marl_edit.geometry import box_corners, corner_xy
from marl_edit.geometry.broadphase import candidate_windows, swept_bounds
from marl_edit.sim.collision import overlap_with


def test_corner_xy_is_box_corners():
    g = torch.Generator().manual_seed(3)
    box = torch.cat(
        [100 * torch.rand(4, 7, 3, generator=g), 1 + 4 * torch.rand(4, 7, 2, generator=g)], -1
    )
    px, py = corner_xy(box)
    ref = box_corners(box)
    assert torch.equal(px, ref[..., 0]) and torch.equal(py, ref[..., 1])


def test_corners_of_an_axis_aligned_box():
    c = box_corners(torch.tensor([1.0, 2.0, 0.0, 4.0, 2.0]))
    # rear-left, front-left, front-right, rear-right; left = -y
    assert torch.equal(c, torch.tensor([[-1.0, 1.0], [3.0, 1.0], [3.0, 3.0], [-1.0, 3.0]]))


def test_broad_phase_keeps_every_overlapping_pair():
    g = torch.Generator().manual_seed(0)
    B, M, K, H, window = 3, 5, 6, 12, 5
    ego = torch.cat([20 * torch.rand(B, M, H, 3, generator=g), torch.full((B, M, H, 2), 2.0)], -1)
    tgt = torch.cat([20 * torch.rand(B, K, H, 3, generator=g), torch.full((B, K, H, 2), 2.0)], -1)
    valid = torch.rand(B, K, H, generator=g) > 0.2
    hits = overlap_with(ego.transpose(1, 2), tgt.transpose(1, 2), valid.transpose(1, 2))
    b, t, m, k = hits.nonzero().unbind(-1)  # [B, H, M, K] -> overlapping pairs
    assert b.numel() > 0
    cb, cm, ck, cw = candidate_windows(
        swept_bounds(ego, None, window), swept_bounds(tgt, valid, window)
    )
    kept = set(zip(cb.tolist(), cm.tolist(), ck.tolist(), cw.tolist(), strict=True))
    for pair in zip(b.tolist(), m.tolist(), k.tolist(), (t // window).tolist(), strict=True):
        assert pair in kept
    assert len(kept) < B * M * K * (-(-H // window))  # and it does prune


def test_invalid_steps_leave_the_bounds_empty():
    box = torch.zeros(1, 1, 4, 5)
    box[..., 3:] = 2.0
    x0, y0, x1, y1 = swept_bounds(box, torch.zeros(1, 1, 4, dtype=torch.bool), 2)
    assert (x0 > x1).all() and (y0 > y1).all()


def test_pairwise_local_is_to_local_of_every_pair():
    from marl_edit.geometry import to_local
    from marl_edit.geometry.frames import pairwise_local

    g = torch.Generator().manual_seed(1)
    xy, yaw = 50 * torch.randn(3, 5, 2, generator=g), torch.randn(3, 5, generator=g)
    x, y = pairwise_local(xy, yaw)
    ref = to_local(xy[:, None, :, :], xy[:, :, None, :], yaw[:, :, None])
    assert torch.allclose(x, ref[..., 0], atol=1e-4) and torch.allclose(y, ref[..., 1], atol=1e-4)
    assert torch.equal(x.diagonal(dim1=1, dim2=2), torch.zeros(3, 5))
