"""Exact collision tests between oriented boxes (the separating-axis theorem), batched in torch.

A box is ``(x, y, yaw, length, width)``: centre [m], heading [rad], extent along the heading [m]
and across it [m], in the project frame (highway-env's: y to the right of +x, yaw measured from
+x towards +y). Every function here is pure torch, broadcasts leading dimensions, runs on any
device and keeps the input's floating dtype (float16/bfloat16 and integer inputs are computed in
float32); there is no Python loop over boxes.

Semantics, shared by every function:

- **Touching counts as overlap.** Two boxes whose boundaries meet with a gap of exactly 0 (an
  edge on an edge, a corner on an edge) overlap. The comparison is ``<=`` on rounded floats, so
  "exactly 0" means "0 up to rounding" (about 1e-14 m in float64 and 1e-6 m in float32 for
  nearby car-sized boxes; the centre offset is formed before rotating, so the distance from the
  origin does not matter). Gaps of 1e-3 m are resolved correctly in both dtypes; the tests check
  that against python-fcl.
- Boxes of zero length or width (segments, points) are allowed; negative sizes are not.
- A box with a NaN field overlaps nothing.

python-fcl is the reference implementation (see ``tests/sim/test_collision.py`` and
``tools/bench_collision.py``); it is not used at run time.
"""

from __future__ import annotations

import torch

from marl_edit.geometry.boxes import as_float, box_corners

__all__ = [
    "agent_collisions",
    "agent_region_collisions",
    "box_corners",
    "obb_overlap",
    "overlap_with",
    "pairwise_overlap",
]

MAX_PAIRS_PER_CHUNK = 1 << 18
"""Box pairs evaluated at once by :func:`agent_collisions` and :func:`agent_region_collisions`.
Bounds their temporary memory (about 100 bytes per pair, so about 25 MiB) and keeps the working
set cache-sized, which is faster on CPU than one big pass (26 vs 47 ns per pair measured)."""

Frame = tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]
"""Per-box SAT inputs (x, y, cos yaw, sin yaw, length / 2, width / 2), six tensors of shape [...]."""


def _frame(box: torch.Tensor) -> Frame:
    """The per-box quantities of the SAT, computed once per box (not once per pair).

    Kept as six separate tensors (structure of arrays): elementwise ops on them are about twice
    as fast as on slices of one [..., 6] tensor. Shape: [..., 5] -> 6 x [...].
    """
    x, y, yaw, length, width = as_float(box).unbind(-1)
    return x, y, torch.cos(yaw), torch.sin(yaw), 0.5 * length, 0.5 * width


def _index(f: Frame, idx) -> Frame:
    """Index each tensor of a frame with the same index (slices, None, index tensors)."""
    return tuple(t[idx] for t in f)  # type: ignore[return-value]


def _frames_overlap(fa: Frame, fb: Frame) -> torch.Tensor:
    """SAT on two broadcastable :data:`Frame` stacks. Shape: 6 x [...] and 6 x [...] -> bool [...].

    Separating-axis theorem for two rectangles A and B: they are disjoint iff some axis among the
    four edge normals u in {a1, a2, b1, b2} (a1 = A's heading, a2 = A's lateral axis, likewise for
    B) separates their projections. With d = centre_B - centre_A and half extents (l, w):

        overlap  <=>  for all u in {a1, a2, b1, b2}:  |d . u| <= r_A(u) + r_B(u)
        r_A(u) = l_A |a1 . u| + w_A |a2 . u|,   r_B(u) = l_B |b1 . u| + w_B |b2 . u|

    The dot products between the axes reduce to c = cos(yaw_B - yaw_A) and s = sin(yaw_B - yaw_A):
    a1.b1 = a2.b2 = c, |a1.b2| = |a2.b1| = |s|. The centre offset d is formed before any rotation,
    so the test's own rounding error is relative to |d| and the box sizes (about 1e-6 m in float32
    for nearby boxes), not to how far the boxes are from the origin.

    Written as fused multiply-adds (addcmul) with in-place abs to keep the op count low; each
    comparison is "<=" (not "not >") so that a NaN anywhere makes the pair not overlap.
    """
    xa, ya, ca, sa, la, wa = fa
    xb, yb, cb, sb, lb, wb = fb
    dx = xb - xa
    dy = yb - ya
    c = torch.addcmul(ca * cb, sa, sb).abs_()  # |cos(yaw_B - yaw_A)|
    s = torch.addcmul(ca * sb, sa, cb, value=-1).abs_()  # |sin(yaw_B - yaw_A)|
    # Axis a1 = (ca, sa): |d . a1| <= l_A + l_B c + w_B s.
    hit = torch.addcmul(dx * ca, dy, sa).abs_() <= torch.addcmul(torch.addcmul(la, lb, c), wb, s)
    # Axis a2 = (-sa, ca): |d . a2| <= w_A + l_B s + w_B c.
    proj = torch.addcmul(dy * ca, dx, sa, value=-1).abs_()
    hit &= proj <= torch.addcmul(torch.addcmul(wa, lb, s), wb, c)
    # Axis b1 = (cb, sb): |d . b1| <= l_B + l_A c + w_A s.
    hit &= torch.addcmul(dx * cb, dy, sb).abs_() <= torch.addcmul(torch.addcmul(lb, la, c), wa, s)
    # Axis b2 = (-sb, cb): |d . b2| <= w_B + l_A s + w_A c.
    proj = torch.addcmul(dy * cb, dx, sb, value=-1).abs_()
    hit &= proj <= torch.addcmul(torch.addcmul(wb, la, s), wa, c)
    return hit


def obb_overlap(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Whether oriented boxes ``a`` and ``b`` overlap (touching counts), by the exact SAT.

    Leading dimensions broadcast. Shape: [..., 5] x [..., 5] -> bool [...].
    """
    dtype = torch.promote_types(as_float(a).dtype, as_float(b).dtype)
    return _frames_overlap(_frame(a.to(dtype)), _frame(b.to(dtype)))


def pairwise_overlap(boxes: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Overlap of every pair of boxes in a set; the diagonal and invalid boxes are False.

    Shape: boxes [..., N, 5], valid bool [..., N] -> bool [..., N, N] (symmetric).
    """
    f = _frame(boxes)
    out = _frames_overlap(_index(f, (..., slice(None), None)), _index(f, (..., None, slice(None))))
    n = boxes.shape[-2]
    eye = torch.eye(n, dtype=torch.bool, device=boxes.device)
    return out & valid[..., :, None] & valid[..., None, :] & ~eye


def overlap_with(
    boxes_a: torch.Tensor,
    boxes_b: torch.Tensor,
    valid_b: torch.Tensor,
    valid_a: torch.Tensor | None = None,
) -> torch.Tensor:
    """Overlap of each box of set A with each box of set B (e.g. AV anchors vs agents).

    Entries with an invalid B box (or invalid A box, where ``valid_a`` is given) are False.
    Shape: boxes_a [..., M, 5], boxes_b [..., K, 5], valid_b bool [..., K],
    valid_a bool [..., M] or None -> bool [..., M, K].
    """
    dtype = torch.promote_types(as_float(boxes_a).dtype, as_float(boxes_b).dtype)
    fa, fb = _frame(boxes_a.to(dtype)), _frame(boxes_b.to(dtype))
    fa, fb = _index(fa, (..., slice(None), None)), _index(fb, (..., None, slice(None)))
    out = _frames_overlap(fa, fb) & valid_b[..., None, :]
    if valid_a is not None:
        out = out & valid_a[..., :, None]
    return out


def agent_collisions(agent_box: torch.Tensor, agent_valid: torch.Tensor) -> torch.Tensor:
    """Pairwise agent-agent overlap at every step; the diagonal and invalid steps are False.

    Only the N (N - 1) / 2 unordered pairs are evaluated (the result is mirrored), in chunks of
    at most :data:`MAX_PAIRS_PER_CHUNK` pairs: B = 256, N = 30, T = 50 needs 11 MiB for the
    result, 6 MiB for the unordered pairs and about 25 MiB of temporaries (about 0.15 s on two
    CPU threads).

    Shape: agent_box [B, N, T, 5], agent_valid bool [B, N, T] -> bool [B, N, N, T].
    """
    b, n, t, _ = agent_box.shape
    f = _frame(agent_box.transpose(1, 2).reshape(b * t, n, 5))  # 6 x [B*T, N]
    valid = agent_valid.permute(0, 2, 1).reshape(b * t, n)
    i, j = torch.triu_indices(n, n, offset=1, device=agent_box.device)
    pairs = torch.zeros(b * t, i.numel(), dtype=torch.bool, device=agent_box.device)
    step = max(1, MAX_PAIRS_PER_CHUNK // max(1, i.numel()))
    for lo in range(0, b * t, step):
        fc, vc = _index(f, slice(lo, lo + step)), valid[lo : lo + step]
        hit = _frames_overlap(_index(fc, (slice(None), i)), _index(fc, (slice(None), j)))
        pairs[lo : lo + step] = hit & vc[:, i] & vc[:, j]
    pairs = pairs.reshape(b, t, -1).transpose(1, 2)  # [B, P, T]
    out = torch.zeros(b, n, n, t, dtype=torch.bool, device=agent_box.device)
    out[:, i, j] = pairs
    out[:, j, i] = pairs
    return out


def agent_region_collisions(
    agent_box: torch.Tensor,
    agent_valid: torch.Tensor,
    region_box: torch.Tensor,
    region_valid: torch.Tensor,
) -> torch.Tensor:
    """Overlap of every agent box (at every step) with every static region box.

    Evaluated in chunks over the batch of at most :data:`MAX_PAIRS_PER_CHUNK` pairs.
    Shape: agent_box [B, N, T, 5], agent_valid bool [B, N, T], region_box [B, R, 5],
    region_valid bool [B, R] -> bool [B, N, R, T].
    """
    b, n, t, _ = agent_box.shape
    r = region_box.shape[1]
    dtype = torch.promote_types(as_float(agent_box).dtype, as_float(region_box).dtype)
    fa = _index(_frame(agent_box.to(dtype)), (slice(None), slice(None), None))  # 6 x [B, N, 1, T]
    fr = _index(_frame(region_box.to(dtype)), (slice(None), None, slice(None), None))  # [B,1,R,1]
    mask = agent_valid[:, :, None, :] & region_valid[:, None, :, None]  # [B, N, R, T]
    out = torch.zeros(b, n, r, t, dtype=torch.bool, device=agent_box.device)
    step = max(1, MAX_PAIRS_PER_CHUNK // max(1, n * r * t))
    for lo in range(0, b, step):
        hi = lo + step
        hit = _frames_overlap(_index(fa, slice(lo, hi)), _index(fr, slice(lo, hi)))
        out[lo:hi] = hit & mask[lo:hi]
    return out
