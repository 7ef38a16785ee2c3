"""Tests for marl_edit.sim.collision against hand-built scenes, python-fcl and highway-env.

python-fcl and highway-env are used for real (no mocks): fcl is the exact reference for random
and near-touching pairs, highway-env's own crash flag is the reference on scripted road scenes.
"""

from __future__ import annotations

import math

import fcl
import numpy as np
import pytest
import torch
from highway_env import utils as hw_utils
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.kinematics import Vehicle

from marl_edit.sim.collision import (
    agent_collisions,
    agent_region_collisions,
    box_corners,
    obb_overlap,
    overlap_with,
    pairwise_overlap,
)

GAP = 1e-3  # [m] signed gap of the constructed near-touching pairs
FCL_HEIGHT = 0.1  # [m] thickness of the 3D boxes handed to fcl (all at z = 0)
DTYPES = [torch.float32, torch.float64]


def box(x, y, yaw=0.0, length=5.0, width=2.0, dtype=torch.float64) -> torch.Tensor:
    return torch.tensor([x, y, yaw, length, width], dtype=dtype)


# ----------------------------------------------------------------------------- references
def fcl_overlap(a: torch.Tensor, b: torch.Tensor) -> np.ndarray:
    """python-fcl's verdict for each pair of thin 3D boxes. Shape: [P, 5] x [P, 5] -> bool [P]."""
    a64 = a.detach().cpu().double().numpy()
    b64 = b.detach().cpu().double().numpy()
    request = fcl.CollisionRequest()

    def objects(boxes: np.ndarray) -> list[fcl.CollisionObject]:
        half = 0.5 * boxes[:, 2]
        quat = np.stack([np.cos(half), 0 * half, 0 * half, np.sin(half)], 1)  # (w, x, y, z)
        trans = np.stack([boxes[:, 0], boxes[:, 1], 0 * half], 1)
        return [
            fcl.CollisionObject(fcl.Box(bx[3], bx[4], FCL_HEIGHT), fcl.Transform(q, t))
            for bx, q, t in zip(boxes, quat, trans, strict=True)
        ]

    out = np.empty(len(a64), dtype=bool)
    for k, (oa, ob) in enumerate(zip(objects(a64), objects(b64), strict=True)):
        result = fcl.CollisionResult()
        fcl.collide(oa, ob, request, result)
        out[k] = result.is_collision
    return out


def make_road() -> Road:
    return Road(network=RoadNetwork.straight_road_network(3), np_random=np.random.RandomState(0))


def hw_box(v: Vehicle) -> list[float]:
    return [float(v.position[0]), float(v.position[1]), float(v.heading), v.LENGTH, v.WIDTH]


def hw_crash(a: torch.Tensor, b: torch.Tensor) -> bool:
    """highway-env's crash flag for two fresh vehicles placed at boxes a and b (5 m x 2 m)."""
    va, vb = hw_vehicles(a, b)
    va.handle_collisions(vb, dt=0)
    assert va.crashed == vb.crashed
    return bool(va.crashed)


def hw_vehicles(*boxes: torch.Tensor) -> list[Vehicle]:
    """Real highway-env vehicles at rest on one 3-lane road, one per box (x, y, yaw, 5, 2)."""
    road = make_road()
    vehicles = []
    for bx in boxes:
        assert bx[3:].tolist() == [Vehicle.LENGTH, Vehicle.WIDTH]
        vehicles.append(Vehicle(road, bx[:2].tolist(), float(bx[2]), 0.0))
    road.vehicles.extend(vehicles)
    return vehicles


# ----------------------------------------------------------------------------- pair generation
def _rand(n: int, lo: float, hi: float, g: torch.Generator) -> torch.Tensor:
    return lo + (hi - lo) * torch.rand(n, generator=g, dtype=torch.float64)


def random_boxes(n: int, g: torch.Generator, world: float = 500.0) -> torch.Tensor:
    """Boxes anywhere in a 1 km square, any heading, pedestrian to bus/region sizes. [n, 5]."""
    return torch.stack(
        [
            _rand(n, -world, world, g),
            _rand(n, -world, world, g),
            _rand(n, -math.pi, math.pi, g),
            _rand(n, 0.3, 20.0, g),
            _rand(n, 0.3, 4.0, g),
        ],
        -1,
    )


def _axes(yaw: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Heading and lateral unit vectors. Shape: [n] -> [n, 2], [n, 2]."""
    c, s = torch.cos(yaw), torch.sin(yaw)
    return torch.stack([c, s], -1), torch.stack([-s, c], -1)


def place_face_contact(a: torch.Tensor, b: torch.Tensor, gap: torch.Tensor, g: torch.Generator):
    """Move b (keeping its heading and size) so that its nearest vertex sits at signed ``gap``
    along the outward normal of a random face of a, over the inner 90 % of that face.

    Truth by construction: gap > 0 -> disjoint (the face normal separates by gap);
    gap < 0 -> overlap (b's vertex lies inside a at depth |gap|). Shape: [n, 5] x 2 -> [n, 5].
    """
    n = a.shape[0]
    a1, a2 = _axes(a[:, 2])
    face = torch.randint(0, 4, (n,), generator=g)
    sign = torch.where(face % 2 == 0, 1.0, -1.0).double()[:, None]
    along = (face < 2)[:, None]
    normal = sign * torch.where(along, a1, a2)  # outward face normal of a
    tangent = torch.where(along, a2, a1)
    half_n = 0.5 * torch.where(along[:, 0], a[:, 3], a[:, 4])  # a's half extent along normal
    half_t = 0.5 * torch.where(along[:, 0], a[:, 4], a[:, 3])  # half length of the face
    # b's vertex with the lowest projection on the normal, relative to b's centre.
    rel = box_corners(b) - b[:, None, :2]  # [n, 4, 2]
    proj = (rel * normal[:, None]).sum(-1)
    k = proj.argmin(-1)
    v_n = proj[torch.arange(n), k]
    v_t = (rel[torch.arange(n), k] * tangent).sum(-1)
    u = _rand(n, -0.9, 0.9, g) * half_t  # where the vertex lands along the face
    b = b.clone()
    b[:, :2] = a[:, :2] + (half_n + gap - v_n)[:, None] * normal + (u - v_t)[:, None] * tangent
    return b


def face_contact_pairs(n: int, gap: torch.Tensor, g: torch.Generator):
    """Random boxes a, b with b touching a face of a at signed ``gap`` (:func:`place_face_contact`).
    A third of the pairs have parallel edges (relative yaw k * pi / 2), so b meets a with a whole
    edge. Shape: [n, 5] x 2."""
    a = random_boxes(n, g)
    b = random_boxes(n, g)
    parallel = torch.rand(n, generator=g) < 1 / 3
    quarter = torch.randint(0, 4, (n,), generator=g).double() * (math.pi / 2)
    b[:, 2] = torch.where(parallel, a[:, 2] + quarter, b[:, 2])
    return a, place_face_contact(a, b, gap, g)


def corner_pairs(n: int, overlap: torch.Tensor, g: torch.Generator):
    """Box b's vertex next to a corner of box a.

    overlap=True: b's vertex lies inside a at GAP from both faces of a's corner, b any heading.
    overlap=False: b's vertex lies GAP outside a's corner along the corner's diagonal m, with b
    turned so that its interior angle at that vertex lies within 35 degrees of m: then the line
    through the vertex perpendicular to m separates the boxes by GAP.
    Shape: [n, 5] x 2.
    """
    a = random_boxes(n, g)
    b = random_boxes(n, g)
    a1, a2 = _axes(a[:, 2])
    s1 = torch.where(torch.rand(n, generator=g) < 0.5, 1.0, -1.0).double()[:, None]
    s2 = torch.where(torch.rand(n, generator=g) < 0.5, 1.0, -1.0).double()[:, None]
    corner = a[:, :2] + s1 * a1 * 0.5 * a[:, 3:4] + s2 * a2 * 0.5 * a[:, 4:5]
    m = (s1 * a1 + s2 * a2) / math.sqrt(2.0)  # outward diagonal at the corner
    # b's interior angle at its rear-left corner spans headings yaw .. yaw + pi/2 (b's +x and +y
    # axes), so its bisector points along yaw + pi/4. Point it within 35 deg of m: then all of b
    # lies in the half-plane (p - vertex) . m >= 0, and a in (p - corner) . m <= 0.
    yaw_m = torch.atan2(m[:, 1], m[:, 0])
    turn = _rand(n, -35.0, 35.0, g) * (math.pi / 180)
    b_yaw_out = yaw_m + turn - math.pi / 4
    b[:, 2] = torch.where(overlap, b[:, 2], b_yaw_out)
    inside = corner - GAP * (s1 * a1 + s2 * a2)
    outside = corner + GAP * m
    vertex = torch.where(overlap[:, None], inside, outside)
    rear_left = box_corners(b)[:, 0] - b[:, :2]
    b[:, :2] = vertex - rear_left
    return a, b


def fcl_pairs(n: int, seed: int):
    """The mixed random set: 50 % face contacts at +-GAP, 20 % corner contacts at +-GAP, 30 %
    unconstrained pairs at random offsets (about half overlapping). a and b are swapped in a
    random half of the pairs. Returns a, b [n, 5] float64 and truth [n] (-1 where unknown)."""
    g = torch.Generator().manual_seed(seed)
    n_face, n_corner = n // 2, n // 5
    n_free = n - n_face - n_corner
    face_gap = torch.where(torch.arange(n_face) % 2 == 0, GAP, -GAP).double()
    fa, fb = face_contact_pairs(n_face, face_gap, g)
    corner_hit = torch.arange(n_corner) % 2 == 0
    ca, cb = corner_pairs(n_corner, corner_hit, g)
    ra, rb = random_boxes(n_free, g), random_boxes(n_free, g)
    reach = 0.5 * (ra[:, 3:].norm(dim=-1) + rb[:, 3:].norm(dim=-1))
    ang = _rand(n_free, -math.pi, math.pi, g)
    dist = reach * _rand(n_free, 0.0, 1.2, g)
    rb[:, 0] = ra[:, 0] + dist * torch.cos(ang)
    rb[:, 1] = ra[:, 1] + dist * torch.sin(ang)
    a = torch.cat([fa, ca, ra])
    b = torch.cat([fb, cb, rb])
    truth = torch.cat([face_gap < 0, corner_hit, torch.zeros(n_free, dtype=torch.bool)]).long()
    truth[n_face + n_corner :] = -1
    swap = torch.rand(n, generator=g) < 0.5
    a, b = torch.where(swap[:, None], b, a), torch.where(swap[:, None], a, b)
    return a, b, truth


# ----------------------------------------------------------------------------- micro scenes
@pytest.mark.parametrize("dtype", DTYPES)
def test_micro_scenes(dtype):
    f = dict(dtype=dtype)
    a = box(0.0, 0.0, **f)
    cases = {
        "1 cm apart along x": (box(5.01, 0.0, **f), False),
        "1 cm overlap along x": (box(4.99, 0.0, **f), True),
        "1 cm apart along y": (box(0.0, 2.01, **f), False),
        "1 cm overlap along y": (box(0.0, 1.99, **f), True),
        "exactly touching (representable)": (box(5.0, 0.0, **f), True),
        "identical": (box(0.0, 0.0, **f), True),
        "inside": (box(0.5, 0.2, 0.3, 2.0, 1.0, **f), True),
        "far away": (box(100.0, -40.0, 1.0, **f), False),
        "diagonally beyond the corner": (box(5.0, 2.05, **f), False),
    }
    # A 45-degree square whose corner points at a's front face (x = 2.5): corner at 2.5 +- 1 cm.
    half_diag = math.sqrt(2.0)  # square of side 2 -> half diagonal sqrt(2)
    cases["45 deg corner 1 cm from the face"] = (
        box(2.5 + 0.01 + half_diag, 0.3, math.pi / 4, 2.0, 2.0, **f),
        False,
    )
    cases["45 deg corner 1 cm into the face"] = (
        box(2.5 - 0.01 + half_diag, 0.3, math.pi / 4, 2.0, 2.0, **f),
        True,
    )
    # a's front-right corner (2.5, 1) at signed distance `gap` from the middle of an edge of a
    # 45-degree square of side 2 (edge normal (1, 1) / sqrt(2), 1 m from the square's centre).
    for gap, hit in ((0.01, False), (-0.01, True)):
        r = (1.0 + gap) / math.sqrt(2.0)
        cases[f"corner to 45 deg edge, gap {gap}"] = (
            box(2.5 + r, 1.0 + r, math.pi / 4, 2.0, 2.0, **f),
            hit,
        )
    for name, (b, expected) in cases.items():
        assert bool(obb_overlap(a, b)) is expected, name
        assert bool(obb_overlap(b, a)) is expected, f"{name} (swapped)"
    for name, (b, expected) in cases.items():
        assert bool(fcl_overlap(a[None], b[None])[0]) is expected, f"fcl disagrees with {name}"


def test_box_corners_order_and_frame():
    c = box_corners(box(1.0, 2.0, math.pi / 2, 4.0, 2.0))
    # Heading +90 deg is +y; in the y-right frame the driver's left is R(yaw) (0, -1) = (+1, 0).
    # So: rear-left (2, 0), front-left (2, 4), front-right (0, 4), rear-right (0, 0).
    expected = torch.tensor([[2.0, 0.0], [2.0, 4.0], [0.0, 4.0], [0.0, 0.0]], dtype=torch.float64)
    torch.testing.assert_close(c, expected)
    x, y = c[:, 0], c[:, 1]
    shoelace = 0.5 * (x * y.roll(-1) - x.roll(-1) * y).sum()
    assert shoelace > 0  # counter-clockwise in the maths sense
    assert box_corners(torch.zeros(3, 7, 5)).shape == (3, 7, 4, 2)


def test_nan_box_overlaps_nothing():
    a = box(0.0, 0.0)
    for field in range(5):
        b = a.clone()
        b[field] = float("nan")
        assert not obb_overlap(a, b)
        assert not obb_overlap(b, a)


# ----------------------------------------------------------------------------- fcl agreement
@pytest.mark.parametrize("dtype", DTYPES)
def test_agrees_with_fcl_on_100k_pairs(dtype):
    n = 100_000
    a, b, truth = fcl_pairs(n, seed=1234)
    a, b = a.to(dtype), b.to(dtype)
    ours = obb_overlap(a, b).numpy()
    ref = fcl_overlap(a, b)  # fcl sees the same (rounded) boxes, in float64
    bad = np.flatnonzero(ours != ref)
    assert bad.size == 0, f"{bad.size} disagreements with fcl, e.g. {a[bad[:3]]} vs {b[bad[:3]]}"
    known = truth >= 0
    assert (ours[known.numpy()] == truth[known].bool().numpy()).all()
    assert 0.3 < ours.mean() < 0.7  # a balanced set
    # The constructed near-touching pairs are 70 % of the set, both signs equally.
    assert known.float().mean() == pytest.approx(0.7, abs=0.01)


def test_fcl_pairs_are_near_touching():
    """The constructed pairs really sit at +-GAP: shifting b by 2 GAP along the pair's
    separating direction flips the verdict for face contacts."""
    g = torch.Generator().manual_seed(7)
    gap = torch.where(torch.arange(2000) % 2 == 0, GAP, -GAP).double()
    a, b = face_contact_pairs(2000, gap, g)
    assert (obb_overlap(a, b) == (gap < 0)).all()
    a2, b2 = face_contact_pairs(2000, -gap, torch.Generator().manual_seed(7))
    assert (obb_overlap(a2, b2) == (gap > 0)).all()


# ----------------------------------------------------------------------------- highway-env
def scripted_hw_pairs(seed: int = 0, n: int = 400) -> tuple[torch.Tensor, torch.Tensor]:
    """Pairs of highway-env cars (5 m x 2 m) on a 3-lane road (lanes at y = 0, 4, 8): followers,
    side-by-side, merging at an angle and crossing, at offsets from deep overlap to metres apart;
    half of the pairs are near-touching, at 5 mm to 3 cm either side of contact."""
    g = torch.Generator().manual_seed(seed)
    size = torch.tensor([Vehicle.LENGTH, Vehicle.WIDTH], dtype=torch.float64).expand(n, 2)
    x = _rand(n, 0.0, 300.0, g)
    lane_y = torch.randint(0, 3, (n,), generator=g).double() * 4.0
    a = torch.cat([torch.stack([x, lane_y, _rand(n, -0.3, 0.3, g)], -1), size], -1)
    kind = torch.arange(n) % 4  # 0: follower, 1: side by side, 2: merging, 3: crossing
    turn = torch.where(kind == 2, _rand(n, -0.8, 0.8, g), _rand(n, -0.1, 0.1, g))
    turn = torch.where(kind == 3, math.pi / 2 + _rand(n, -0.5, 0.5, g), turn)
    b = a.clone()
    b[:, 2] = a[:, 2] + turn
    dx = torch.where(kind == 1, _rand(n, -3.0, 3.0, g), _rand(n, -8.0, 8.0, g))
    dy = torch.where(kind == 1, _rand(n, 1.0, 4.0, g), _rand(n, -3.0, 3.0, g))
    b[:, 0], b[:, 1] = a[:, 0] + dx, a[:, 1] + dy
    gap = _rand(n, 0.005, 0.03, g) * torch.where(torch.arange(n) % 2 == 0, 1.0, -1.0).double()
    near = torch.rand(n, generator=g) < 0.5
    b = torch.where(near[:, None], place_face_contact(a, b, gap, g), b)
    return a, b


def test_agrees_with_highway_env_crash_flag():
    a, b = scripted_hw_pairs()
    ours = obb_overlap(a, b)
    theirs = torch.tensor([hw_crash(a[k], b[k]) for k in range(a.shape[0])])
    assert 0.2 < ours.double().mean() < 0.8
    bad = (ours != theirs).nonzero().flatten()
    assert bad.numel() == 0, f"disagree with highway-env at {a[bad[:3]]} / {b[bad[:3]]}"
    # highway-env's SAT on its own vehicle polygons (what handle_collisions calls after its
    # bounding-circle pre-check), and its polygon matches box_corners up to the corner order.
    for k in range(0, a.shape[0], 7):
        va, vb = hw_vehicles(a[k], b[k])
        zero = np.zeros(2)
        hit, _, _ = hw_utils.are_polygons_intersecting(va.polygon(), vb.polygon(), zero, zero)
        assert hit == bool(ours[k])


def test_box_corners_match_highway_env_polygon():
    """highway-env lists corners rear-left, rear-right, front-right, front-left (+ the first
    again); box_corners lists rear-left, front-left, front-right, rear-right."""
    g = torch.Generator().manual_seed(11)
    boxes = torch.cat([random_boxes(20, g)[:, :3], torch.tensor([[5.0, 2.0]]).expand(20, 2)], -1)
    for bx in boxes:
        (v,) = hw_vehicles(bx)
        poly = torch.from_numpy(v.polygon())
        torch.testing.assert_close(box_corners(bx), poly[[0, 3, 2, 1]])


def test_highway_env_exact_touch_counts_as_crash():
    """Both sides treat an exact (representable) touch as a collision: highway-env separates only
    when interval_distance > 0, obb_overlap uses <=."""
    a, b = box(10.0, 4.0), box(15.0, 4.0)
    assert hw_crash(a, b) and bool(obb_overlap(a, b))
    a, b = box(10.0, 4.0), box(10.0, 6.0)
    assert hw_crash(a, b) and bool(obb_overlap(a, b))


@pytest.mark.parametrize("scene", ["rear_end", "merge", "side_swipe_near_miss", "side_swipe_hit"])
def test_highway_env_stepping_crash_flag(scene):
    """Step real highway-env vehicles and compare the crash flag with obb_overlap at each step.

    The loop is Road.step(dt) with the collision look-ahead set to 0: Road.step passes dt to
    handle_collisions, which also flags vehicles whose boxes *would* meet within one more step at
    constant velocity (will_intersect -> impact -> crashed at the next step). obb_overlap tests
    the boxes as they are, so the comparison uses handle_collisions(other, dt=0).
    """
    road = make_road()
    dt = 0.1
    if scene == "rear_end":
        a = Vehicle(road, [50.0, 4.0], 0.0, 30.0)
        b = Vehicle(road, [70.0, 4.0], 0.0, 20.0)
    elif scene == "merge":
        a = Vehicle(road, [50.0, 0.0], 0.0, 25.0)
        b = Vehicle(road, [54.0, 4.5], -0.25, 25.0)
    else:
        # Side by side, b drifting towards a by 0.5 m over the 4 s: b's nearest corner ends
        # about 2 cm clear of a (near miss) or about 2 cm into a (hit, late in the run).
        dy = 2.53 if scene == "side_swipe_near_miss" else 2.49
        a = Vehicle(road, [50.0, 0.0], 0.0, 25.0)
        b = Vehicle(road, [50.0, dy], -0.005, 25.0)
    road.vehicles.extend([a, b])
    crashed, overlap = [], []
    for _ in range(40):
        for v in road.vehicles:
            v.step(dt)
        for i, v in enumerate(road.vehicles):
            for other in road.vehicles[i + 1 :]:
                v.handle_collisions(other, dt=0)
        crashed.append(a.crashed)
        overlap.append(bool(obb_overlap(torch.tensor(hw_box(a)), torch.tensor(hw_box(b)))))
    # crashed is sticky (and after a crash highway-env pushes the cars apart): compare the
    # running "has overlapped" flag with it at every step.
    assert crashed == list(np.logical_or.accumulate(overlap))
    assert any(crashed) is (scene != "side_swipe_near_miss")


@pytest.mark.parametrize("scene", ["rear_end", "merge", "side_swipe_hit"])
def test_highway_env_road_step_crash_step(scene):
    """Road.step(dt) as highway-env runs it, look-ahead included, against obb_overlap on a twin
    run with collision checks off (the same motion, as no impact has happened yet).

    No box overlap may come before highway-env's first crash, and highway-env's first crash comes
    at the first overlap step or, through its one-step constant-velocity look-ahead, one earlier.
    """
    starts = {
        "rear_end": ([50.0, 4.0], 0.0, 30.0, [70.0, 4.0], 0.0, 20.0),
        "merge": ([50.0, 0.0], 0.0, 25.0, [54.0, 4.5], -0.25, 25.0),
        "side_swipe_hit": ([50.0, 0.0], 0.0, 25.0, [50.0, 2.49], -0.005, 25.0),
    }[scene]
    pa, ha, va, pb, hb, vb = starts
    road, twin = make_road(), make_road()
    cars = [Vehicle(road, pa, ha, va), Vehicle(road, pb, hb, vb)]
    ghosts = [Vehicle(twin, pa, ha, va), Vehicle(twin, pb, hb, vb)]
    for g in ghosts:
        g.check_collisions = False
    road.vehicles.extend(cars)
    twin.vehicles.extend(ghosts)
    crashed, overlap = [], []
    for _ in range(40):
        road.step(0.1)
        twin.step(0.1)
        crashed.append(cars[0].crashed)
        boxes = [torch.tensor(hw_box(g)) for g in ghosts]
        overlap.append(bool(obb_overlap(*boxes)))
    assert not any(g.crashed for g in ghosts)
    k_hw, k_obb = crashed.index(True), overlap.index(True)
    assert not any(overlap[:k_hw])
    assert k_hw in (k_obb - 1, k_obb)


# ----------------------------------------------------------------------------- batched helpers
@pytest.mark.parametrize("dtype", DTYPES)
def test_pairwise_overlap_masks_and_symmetry(dtype):
    g = torch.Generator().manual_seed(3)
    boxes = random_boxes(4 * 3 * 12, g, world=10.0).reshape(4, 3, 12, 5).to(dtype)
    valid = torch.rand(4, 3, 12, generator=g) < 0.8
    out = pairwise_overlap(boxes, valid)
    assert out.shape == (4, 3, 12, 12) and out.dtype == torch.bool
    assert not out.diagonal(dim1=-2, dim2=-1).any()
    assert (out == out.transpose(-1, -2)).all()
    assert not out[~valid].any() and not out.transpose(-1, -2)[~valid].any()
    ref = obb_overlap(boxes[..., :, None, :], boxes[..., None, :, :])
    eye = torch.eye(12, dtype=torch.bool)
    assert (out == (ref & valid[..., :, None] & valid[..., None, :] & ~eye)).all()
    assert out.any()  # the scene is dense enough to have collisions


@pytest.mark.parametrize("dtype", DTYPES)
def test_overlap_with_shapes_and_masks(dtype):
    g = torch.Generator().manual_seed(4)
    anchors = random_boxes(2 * 9, g, world=10.0).reshape(2, 9, 5).to(dtype)
    agents = random_boxes(2 * 30, g, world=10.0).reshape(2, 30, 5).to(dtype)
    valid = torch.rand(2, 30, generator=g) < 0.7
    out = overlap_with(anchors, agents, valid)
    assert out.shape == (2, 9, 30)
    assert not out[..., ~valid[0]][0].any() and not out[1][:, ~valid[1]].any()
    ref = obb_overlap(anchors[:, :, None], agents[:, None]) & valid[:, None]
    assert (out == ref).all() and out.any()
    valid_a = torch.tensor([True] * 5 + [False] * 4).expand(2, 9)
    out_a = overlap_with(anchors, agents, valid, valid_a=valid_a)
    assert (out_a == (ref & valid_a[..., None])).all()
    # Leading dims broadcast: one anchor set against a batch of agent sets.
    out_b = overlap_with(anchors[0], agents, valid)
    assert out_b.shape == (2, 9, 30)
    assert (out_b[0] == out[0]).all()


def test_obb_overlap_broadcasts():
    a = torch.zeros(3, 1, 5, dtype=torch.float64)
    a[..., 3:] = torch.tensor([5.0, 2.0], dtype=torch.float64)
    b = a.clone().reshape(1, 3, 5)
    b[..., 0] = torch.tensor([0.0, 4.9, 5.1], dtype=torch.float64)
    out = obb_overlap(a, b)
    assert out.shape == (3, 3)
    assert out.tolist() == [[True, True, False]] * 3
    assert obb_overlap(a.float(), b).dtype == torch.bool  # mixed dtypes promote


@pytest.mark.parametrize("dtype", DTYPES)
def test_agent_collisions(dtype, monkeypatch):
    g = torch.Generator().manual_seed(5)
    b_, n, t = 3, 8, 6
    boxes = random_boxes(b_ * n * t, g, world=8.0).reshape(b_, n, t, 5).to(dtype)
    valid = torch.rand(b_, n, t, generator=g) < 0.8
    out = agent_collisions(boxes, valid)
    assert out.shape == (b_, n, n, t) and out.dtype == torch.bool
    ref = pairwise_overlap(boxes.permute(0, 2, 1, 3), valid.permute(0, 2, 1)).permute(0, 2, 3, 1)
    assert (out == ref).all() and out.any()
    assert not out.diagonal(dim1=1, dim2=2).any()
    # Tiny chunks give the same answer.
    monkeypatch.setattr("marl_edit.sim.collision.MAX_PAIRS_PER_CHUNK", 5)
    assert (agent_collisions(boxes, valid) == out).all()


@pytest.mark.parametrize("dtype", DTYPES)
def test_agent_region_collisions(dtype, monkeypatch):
    g = torch.Generator().manual_seed(6)
    b_, n, t, r = 2, 5, 7, 4
    boxes = random_boxes(b_ * n * t, g, world=15.0).reshape(b_, n, t, 5).to(dtype)
    valid = torch.rand(b_, n, t, generator=g) < 0.8
    regions = random_boxes(b_ * r, g, world=15.0).reshape(b_, r, 5).to(dtype)
    regions[..., 3] *= 2.0
    region_valid = torch.tensor([[True, True, False, True], [True, False, True, True]])
    out = agent_region_collisions(boxes, valid, regions, region_valid)
    assert out.shape == (b_, n, r, t)
    ref = obb_overlap(boxes[:, :, None, :, :], regions[:, None, :, None, :])
    ref &= valid[:, :, None, :] & region_valid[:, None, :, None]
    assert (out == ref).all() and out.any()
    monkeypatch.setattr("marl_edit.sim.collision.MAX_PAIRS_PER_CHUNK", 3)
    assert (agent_region_collisions(boxes, valid, regions, region_valid) == out).all()


def test_agent_collisions_full_size():
    """B = 256, N = 30, T = 50 (11.5 M ordered pairs) runs and agrees with a slice."""
    g = torch.Generator().manual_seed(8)
    b_, n, t = 256, 30, 50
    x = _rand(b_ * n, 0.0, 200.0, g).reshape(b_, n, 1) + torch.arange(t) * 2.5
    y = torch.randint(0, 3, (b_, n, 1), generator=g).double() * 4.0 + torch.zeros(t)
    yaw = _rand(b_ * n, -0.05, 0.05, g).reshape(b_, n, 1) + torch.zeros(t)
    size = torch.tensor([5.0, 2.0], dtype=torch.float64).expand(b_, n, t, 2)
    boxes = torch.cat([x[..., None], y[..., None], yaw[..., None], size], -1).float()
    valid = torch.ones(b_, n, t, dtype=torch.bool)
    out = agent_collisions(boxes, valid)
    assert out.shape == (b_, n, n, t)
    assert (out[7] == agent_collisions(boxes[7:8], valid[7:8])[0]).all()


# ----------------------------------------------------------------------------- devices
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.gpu
@pytest.mark.parametrize("dtype", DTYPES)
def test_cuda_matches_cpu(dtype):
    a, b, truth = fcl_pairs(20_000, seed=99)
    a, b = a.to(dtype), b.to(dtype)
    cpu = obb_overlap(a, b)
    gpu = obb_overlap(a.cuda(), b.cuda())
    assert gpu.device.type == "cuda"
    assert (gpu.cpu() == cpu).all()
    known = truth >= 0
    assert (cpu[known] == truth[known].bool()).all()
    boxes = a[:600].reshape(4, 5, 30, 5).permute(0, 2, 1, 3).contiguous()
    valid = torch.ones(4, 30, 5, dtype=torch.bool)
    assert (
        agent_collisions(boxes.cuda(), valid.cuda()).cpu() == agent_collisions(boxes, valid)
    ).all()
