"""nuScenes-R geometry, fourth audit: the exact margin test, decisions within 1e-4 m of d_min in
global coordinates, corridors whose futures differ in length, adversarial degenerate corridors,
a detection that leaves the relevant area, and the parameters of the area and the margin.

Every expectation is computed here, independently of sparsekit: a box's footprint is the convex
hull of its four corners (centre, length along the heading `yaw`, width across; a zero size
gives the segment or point it is), a corridor is the convex hull of the union of those
footprints (SToRe3D eq. 1), distances are shapely's, and relevance is `distance <= d_min`
(eq. 2). The earlier audits (`test_corridor_geometry_audit.py`, `_audit2.py`, `_audit3.py`)
are not repeated.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
from eval_builders import box
from shapely.geometry import MultiPoint
from shapely.ops import unary_union

from sparsekit.data.agents import EGO_SIZE
from sparsekit.data.nuscenes_reader import _box, _futures
from sparsekit.errors import UserError
from sparsekit.eval.corridor import corridor_distance, swept_hulls
from sparsekit.eval.detection import load_pair
from sparsekit.eval.nuscenes_r import RelevantArea, relevant_area_metrics
from sparsekit.eval.relevance import (
    D_MIN,
    choose_margin,
    relevance_labels,
    sample_corridor_distance,
    sample_relevance,
)

# ---------------------------------------------------------------- reference geometry


def footprint(x, y, length, width, yaw):
    """The BEV footprint of one box: the hull of its corners (a polygon, segment or point)."""
    c, s = math.cos(yaw), math.sin(yaw)
    half = [(1, 1), (1, -1), (-1, -1), (-1, 1)]
    corners = [
        (x + c * a * length / 2 - s * b * width / 2, y + s * a * length / 2 + c * b * width / 2)
        for a, b in half
    ]
    return MultiPoint(corners).convex_hull


def corridor(rows):
    """conv(union of the footprints) of `[x, y, length, width, yaw]` rows without NaN."""
    shapes = [footprint(*r) for r in rows if np.isfinite(r).all()]
    return unary_union(shapes).convex_hull if shapes else None


def rows(x, y, yaw, length=4.0, width=2.0, steps=11):
    """`(steps, 5)` rows from per-step (or constant) x, y, yaw."""
    t = np.zeros(steps)
    x, y, yaw = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (x, y, yaw)), t)[:3]
    return np.stack([x, y, np.full(steps, length), np.full(steps, width), yaw], axis=1)


# ---------------------------------------------------------------- the margin test (eq. 2)


def test_relevance_is_the_exact_distance_not_a_polygonal_buffer_intersection():
    # The parked 4 x 2 ego has its front-left corner at (2, 1). shapely's buffer by d_min puts
    # vertices on the rounding arc around it; half-way between the first two (at half the
    # step above +x) the buffer reaches only d_min cos(step / 2). A pedestrian (0.6 x 0.6)
    # turned so that one of its corners points back at the ego's corner, half-way between that
    # reach and d_min along the ray: eq. 2 says relevant; the polygonal buffer misses it.
    ego = rows(0.0, 0.0, 0.0)
    e = corridor(ego)
    arc = np.array(e.buffer(D_MIN).exterior.coords) - [2.0, 1.0]
    arc = arc[(arc >= -1e-9).all(axis=1)]
    step = np.sort(np.arctan2(arc[:, 1], arc[:, 0]))[1]  # the first angle above 0
    half = step / 2
    reach = D_MIN * math.cos(half)
    gap = (reach + D_MIN) / 2
    ray = np.array([math.cos(half), math.sin(half)])
    tip = np.array([2.0, 1.0]) + gap * ray
    centre = tip + 0.3 * math.sqrt(2) * ray  # its corner at 45 deg + yaw + 90 deg points back
    walker = rows(*centre, math.pi / 4 + half, 0.6, 0.6)
    a = corridor(walker)
    assert a.distance(e) == pytest.approx(gap, abs=1e-12) and reach < gap < D_MIN
    assert not e.buffer(D_MIN).intersects(a)  # the inscribed buffer polygon falls short
    assert e.buffer(D_MIN, quad_segs=256).intersects(a)  # a rounder one does not
    assert corridor_distance(ego, walker[None]) == pytest.approx([gap], abs=1e-12)
    assert relevance_labels(ego, walker[None]).tolist() == [True]


# ---------------------------------------------------------------- precision at the threshold

G0, PSI = np.array([9876.543, -5432.109]), 0.7  # the ego's global start and heading
HEADING = np.array([math.cos(PSI), math.sin(PSI)])
LEFT = np.array([-math.sin(PSI), math.cos(PSI)])
DELTAS = (-3e-4, -2e-4, -1e-4, 1e-4, 2e-4, 3e-4)  # each agent's gap minus d_min


def world_from(xy, yaw, z=0.0):
    c, s = math.cos(yaw), math.sin(yaw)
    m = np.eye(4)
    m[:2, :2] = [[c, -s], [s, c]]
    m[:2, 3], m[2, 3] = xy, z
    return m


def near_threshold_scene():
    """An ego driving 3 m/s along PSI from G0 for 5 s; beside its path, alternately left and
    right, 4.6 x 2.0 cars parked parallel to it with gaps d_min + delta to its 1.73-m-wide
    corridor. Returns the ego's global centres, the cars' and what the reader makes of them."""
    ego_xy = [G0 + 1.5 * k * HEADING for k in range(11)]
    ego_poses = np.stack([world_from(p, PSI) for p in ego_xy])
    cars = []
    for i, delta in enumerate(DELTAS):
        lateral = (1 if i % 2 == 0 else -1) * (EGO_SIZE[1] / 2 + D_MIN + delta + 1.0)
        cars.append(G0 + (2.0 + 2.5 * i) * HEADING + lateral * LEFT)  # within the ego's reach
    frames, boxes = [], []
    for k, ego_pose in enumerate(ego_poses):
        frame = {"instance": [], "global": []}
        box_rows = []
        for i, (x, y) in enumerate(cars):
            ann = {
                "token": f"{i}-{k}",
                "translation": [x, y, 0.9],
                "size": [2.0, 4.6, 1.7],
                "rotation": [math.cos(PSI / 2), 0.0, 0.0, math.sin(PSI / 2)],
            }
            row, world_from_box = _box(None, ann, ego_pose, np.linalg.inv(ego_pose))
            frame["instance"].append(i)
            frame["global"].append(world_from_box)
            box_rows.append(row)
        frames.append(frame)
        boxes.append(np.array(box_rows, dtype=np.float32))
    futures, ego_future = _futures(frames, ego_poses)
    return ego_xy, cars, boxes[0], futures[0], ego_future[0]


def test_decisions_a_tenth_of_a_millimetre_from_d_min_survive_global_coordinates():
    # The scene is near (1e4, -5e3) m, where float32 holds positions to ~1 mm. The reader
    # moves annotations into the ego frame in float64 before its float32 futures, so gaps of
    # d_min -+ 0.1 mm come out within 1e-6 m, and the labels are those of the exact gaps.
    ego_xy, cars, boxes, future, ego_future = near_threshold_scene()
    expected = [delta <= 0 for delta in DELTAS]
    ego_rows = [(x, y, *EGO_SIZE, PSI) for x, y in ego_xy]
    exact = [corridor([(x, y, 4.6, 2.0, PSI)]).distance(corridor(ego_rows)) for x, y in cars]
    np.testing.assert_allclose(exact, D_MIN + np.array(DELTAS), atol=1e-9)
    d = sample_corridor_distance(boxes, future, ego_future)
    np.testing.assert_allclose(d, D_MIN + np.array(DELTAS), atol=1e-6)
    assert sample_relevance(boxes, future, ego_future).tolist() == expected

    # The same corridors from float32 global centres would decide otherwise for some cars.
    def r32(v):
        return float(np.float32(v))

    ego32 = corridor([(r32(x), r32(y), *EGO_SIZE, PSI) for x, y in ego_xy])
    rounded = [corridor([(r32(x), r32(y), 4.6, 2.0, PSI)]).distance(ego32) for x, y in cars]
    assert [r <= D_MIN for r in rounded] != expected


# ---------------------------------------------------------------- futures of unequal length


def test_an_agents_steps_count_where_the_egos_future_has_run_out():
    # The ego (4.08 x 1.73) drives +x at 2 m/s and its future is known until tau = 2 s only:
    # its corridor ends at x = 4 + 2.04 = 6.04. A 4 x 2 car comes towards it along y = 0
    # from x = 20 at 2.5 m/s, its future known for all 5 s: its corridor runs down to
    # 7.5 - 2 = 5.5 and overlaps the ego's (distance 0, relevant). Cutting the car's corridor
    # to the ego's steps would leave it at 15 - 2 = 13, 6.96 m away, not relevant.
    tau = np.arange(11) * 0.5
    ego_future = np.stack([2 * tau, 0 * tau, 0 * tau], axis=1)
    ego_future[5:] = np.nan
    car = np.stack([20 - 2.5 * tau, 0 * tau, np.full(11, math.pi)], axis=1)
    boxes = np.zeros((1, 9))
    boxes[0, 3:5] = [4.0, 2.0]
    ego_rows = [(x, y, *EGO_SIZE, yaw) for x, y, yaw in ego_future[:5]]
    full = corridor([(x, y, 4.0, 2.0, yaw) for x, y, yaw in car]).distance(corridor(ego_rows))
    cut = corridor([(x, y, 4.0, 2.0, yaw) for x, y, yaw in car[:5]]).distance(corridor(ego_rows))
    assert full == 0.0 and cut == pytest.approx(6.96)
    assert sample_corridor_distance(boxes, car[None], ego_future).tolist() == [0.0]
    assert sample_relevance(boxes, car[None], ego_future).tolist() == [True]


# ---------------------------------------------------------------- adversarial corridors


def adversarial_agents(rng, steps):
    """`(n, steps, 5)` agents of every degenerate kind, around an ego near the origin."""
    t = np.arange(steps) * 0.5
    out = []
    for _ in range(12):
        x0, y0 = rng.uniform(-25, 25, 2)
        vx, vy = rng.normal(0, 3, 2)
        heading = math.atan2(vy, vx)
        length, width = rng.uniform(0.3, 8, 2)
        out += [
            rows(x0, y0, rng.uniform(-4, 4), length, width, steps),  # identical footprints
            rows(x0 + vx * t, y0 + vy * t, heading, length, 1e-9, steps),  # a sliver
            rows(x0 + vx * t, y0 + vy * t, heading, 1e-9, width, steps),  # a sliver across
            rows(x0 + vx * t, y0 + vy * t, heading, length, 0.0, steps),  # collinear sticks
            rows(x0 + vx * t, y0 + vy * t, rng.uniform(-4, 4), 0.0, 0.0, steps),  # a point
            rows(x0, y0, 0.3, 0.0, 0.0, steps),  # a parked point
            rows(
                x0 + vx * t, y0 + vy * t, heading + rng.normal(0, 0.2, steps), length, width, steps
            ),  # a wobbling car
        ]
        single = np.full((steps, 5), np.nan)
        single[rng.integers(steps)] = [x0, y0, length, width, heading]
        out.append(single)  # seen once
    return np.stack(out)


@pytest.mark.parametrize(("offset", "steps"), [(0.0, 11), (1e5, 11), (3e4, 41)])
def test_degenerate_corridors_equal_the_reference_hulls_in_any_frame(offset, steps):
    # Slivers, identical and collinear footprints, points and single sightings, over the
    # paper's 11 keyframes and over a long 20-s horizon (41), near the ego's path, and moved
    # by one rigid motion to 1e5 m. The reference is built in the ego frame: there, shapely's
    # union overlay is sound, while at 1e5 m it loses 1e-9-wide slivers (their width is below
    # the coordinates' resolution) and returns an empty union or a wrong hull; distances do
    # not change under a rigid motion, and the reference hulls are moved alike.
    rng = np.random.default_rng(steps + int(offset))
    t = np.arange(steps) * 0.5
    ego = rows(2.5 * t, 0.1 * t**2, 0.08 * t, *EGO_SIZE, steps)
    agents = np.concatenate([adversarial_agents(rng, steps), ego[None]])  # the last: the ego's path
    e = corridor(ego)
    references = [corridor(a) for a in agents]
    expected = np.array([r.distance(e) for r in references])
    assert expected[-1] == 0.0 and (expected > 0).sum() > 20
    angle = 1.1
    c, s = math.cos(angle), math.sin(angle)
    shift = np.array([offset, -offset / 3])

    def moved(r):
        out = r.copy()
        out[..., 0] = c * r[..., 0] - s * r[..., 1] + shift[0]
        out[..., 1] = s * r[..., 0] + c * r[..., 1] + shift[1]
        out[..., 4] = r[..., 4] + angle
        return out

    np.testing.assert_allclose(corridor_distance(moved(ego), moved(agents)), expected, atol=1e-8)
    for hull, reference in zip(swept_hulls(moved(agents)), references, strict=True):
        reference = shapely.transform(reference, lambda p: p @ [[c, s], [-s, c]] + shift)
        assert hull.area == pytest.approx(reference.area, abs=1e-6)
        assert shapely.hausdorff_distance(hull, reference) < 1e-8


# ---------------------------------------------------------------- relevant area (RA)


def test_a_detection_just_outside_the_area_leaves_its_object_inside_unmatched():
    # Cars at 5 m and 19.8 m ahead; the second one's detection sits 0.5 m further, at 20.3 m,
    # outside the 20-m area, and is cut before matching: the car at 19.8 m is a miss. One TP
    # (score 0.5) out of two ground truths: precision 1 up to recall 0.5, so 40 of the 90
    # recall points from 0.11 on hold 1 - 0.1: AP = 40 * 0.9 / 90 / 0.9 = 4/9 at every
    # threshold, where without the area the 0.5-m detection matches from 1 m on (AP 1).
    ego = {"translation": [0.0, 0.0, 0.0], "rotation": [1.0, 0.0, 0.0, 0.0]}
    gts = [box("s0", 5.0, 0.0, relevant=True), box("s0", 19.8, 0.0, relevant=True)]
    preds = [box("s0", 20.3, 0.0, score=0.9), box("s0", 5.0, 0.0, score=0.5)]
    gt = {"meta": {}, "ego_poses": {"s0": ego}, "results": {"s0": gts}}
    pred = {"meta": {}, "results": {"s0": preds}}
    ra = relevant_area_metrics(load_pair(gt, pred))
    assert ra["num_gt"] == 2 and ra["num_pred"] == 1
    for th in ("0.5", "1.0", "2.0", "4.0"):
        assert ra["label_aps"]["car"][th] == pytest.approx(4 / 9, abs=1e-12)
    wide = relevant_area_metrics(load_pair(gt, pred), RelevantArea(radius=30.0))
    assert wide["label_aps"]["car"]["1.0"] == pytest.approx(1.0)


@pytest.mark.parametrize("radius", [0.0, -5.0, math.nan, math.inf])
def test_a_relevant_area_without_a_positive_finite_radius_is_a_user_error(radius):
    # Before: RelevantArea(0), (-5) or (nan) kept no box and scored every class 0 silently,
    # and (inf) kept every box: no area at all.
    with pytest.raises(UserError, match="radius") as err:
        RelevantArea(radius)
    assert err.value.key == "radius" and "e.g. 20" in str(err.value)


@pytest.mark.parametrize("percentile", [-1.0, 100.5, math.nan])
def test_a_margin_percentile_outside_0_to_100_is_a_user_error(percentile):
    # Before: numpy's ValueError "Percentiles must be in the range [0, 100]", a traceback.
    with pytest.raises(UserError, match="percentile") as err:
        choose_margin(np.arange(10.0), percentile)
    assert err.value.key == "percentile"
    assert choose_margin(np.arange(11.0), 0.0) == 0.0
    assert choose_margin(np.arange(11.0), 100.0) == 10.0
