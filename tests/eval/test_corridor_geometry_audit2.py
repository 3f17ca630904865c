"""Future interaction corridors against shapely reference geometry (SToRe3D eqs. 1-2, nuScenes-R).

Every expectation is computed here, independently of `sparsekit.eval.corridor`: each box is the
nuScenes devkit's footprint (`Box.corners` with size `[w, l, h]`, the length along the box's x
axis, rotated by its quaternion; `bottom_corners` are columns 2, 3, 7, 6) as a shapely polygon,
the corridor is the convex hull of the union of those polygons, and distances are shapely's.
Our corridor rows are `[x, y, length, width, yaw]`.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
from eval_builders import box
from scipy.spatial.transform import Rotation
from shapely.geometry import LineString, Point, Polygon
from shapely.ops import unary_union

from sparsekit.data.nuscenes_reader import _box
from sparsekit.eval.corridor import box_corners, corridor_distance, swept_hulls
from sparsekit.eval.detection import load_pair
from sparsekit.eval.nuscenes_r import RelevantArea, relevant_area_metrics
from sparsekit.eval.relevance import D_MIN, corridor_poses, relevance_labels

STEPS = 11  # tau = 0, 0.5, ..., 5 s
T = np.arange(STEPS) * 0.5


def devkit_bottom_corners(x, y, wlh, yaw):
    """`(4, 2)` BEV corners of a devkit `Box(center, wlh, Quaternion(axis=z, angle=yaw))` in
    `bottom_corners` order: front right, front left, rear left, rear right."""
    w, length, h = wlh
    local = np.vstack(
        (
            length / 2 * np.array([1, 1, 1, 1, -1, -1, -1, -1]),
            w / 2 * np.array([1, -1, -1, 1, 1, -1, -1, 1]),
            h / 2 * np.array([1, 1, -1, -1, 1, 1, -1, -1]),
        )
    )
    rotation = Rotation.from_quat([0, 0, math.sin(yaw / 2), math.cos(yaw / 2)]).as_matrix()
    corners = rotation @ local + np.array([x, y, 0.0])[:, None]
    return corners[:2, [2, 3, 7, 6]].T


def footprint(row):
    """The shapely geometry of one `[x, y, length, width, yaw]` box: a polygon, or for a box
    of zero width or length the segment (or point) it degenerates to."""
    x, y, length, width, yaw = row
    corners = devkit_bottom_corners(x, y, (width, length, 1.5), yaw)
    if length > 0 and width > 0:
        return Polygon(corners)
    ends = np.unique(corners, axis=0)
    return Point(ends[0]) if len(ends) == 1 else LineString(ends[[0, -1]])


def reference_corridor(rows):
    """conv(union of the boxes) over the rows without NaN; None if there are none."""
    boxes = [footprint(r) for r in rows if np.isfinite(r).all()]
    return unary_union(boxes).convex_hull if boxes else None


def reference_distance(ego, agent):
    e, a = reference_corridor(ego), reference_corridor(agent)
    return math.nan if e is None or a is None else a.distance(e)


def rows(x, y, yaw, length=4.0, width=2.0):
    """`(T, 5)` rows from per-step (or constant) x, y, yaw."""
    x, y, yaw = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (x, y, yaw)), T)[:3]
    return np.stack([x, y, np.full(x.shape, length), np.full(x.shape, width), yaw], axis=1)


def random_agents(rng, n, offset=0.0):
    """`(n, 11, 5)` agents moving at random, turning at random, some steps absent."""
    t = np.arange(STEPS)[None, :, None] * 0.5
    xy = rng.uniform(-40, 40, (n, 1, 2)) + offset + rng.normal(0, 5, (n, 1, 2)) * t
    size = np.broadcast_to(rng.uniform(0.3, 12, (n, 1, 2)), (n, STEPS, 2))
    yaw = rng.uniform(-math.pi, math.pi, (n, 1, 1)) + rng.normal(0, 0.3, (n, 1, 1)) * t
    agents = np.concatenate([xy, size, yaw], axis=2)
    agents[rng.random((n, STEPS)) < 0.25] = np.nan
    return agents


# Ego 4.08 x 1.73 accelerating along a gentle left curve.
EGO = rows(3 * T, 0.15 * T**2, np.linspace(0, 0.3, STEPS), 4.08, 1.73)


def test_box_corners_are_the_devkit_bottom_corners_with_length_along_the_heading():
    # nuScenes size [w, l, h] = [1.9, 4.6, 1.7]: our row takes l, w; front left, front right,
    # rear right, rear left are the devkit's bottom corners 1, 0, 3, 2.
    rng = np.random.default_rng(11)
    for yaw in [0.0, 0.4, math.pi / 2, 2.9, -1.2, -math.pi]:
        x, y = rng.uniform(-50, 50, 2)
        expected = devkit_bottom_corners(x, y, (1.9, 4.6, 1.7), yaw)[[1, 0, 3, 2]]
        corners = box_corners(np.array([x, y, 4.6, 1.9, yaw]))
        np.testing.assert_allclose(corners, expected, atol=1e-12)
        assert Polygon(corners).is_valid and Polygon(corners).area == pytest.approx(4.6 * 1.9)


def test_the_reader_turns_a_devkit_annotation_into_a_row_whose_footprint_is_the_devkits():
    # An annotation 20 m ahead-left of an ego turned by 0.7 rad at (1200, -300): size [w, l, h]
    # = [2.0, 5.0, 1.8], global yaw 1.9. In the ego frame its box is the devkit box moved by
    # the inverse pose: centre R(-0.7) (p - e), yaw 1.9 - 0.7.
    ego_yaw, e = 0.7, np.array([1200.0, -300.0])
    world_from_ego = np.eye(4)
    world_from_ego[:3, :3] = Rotation.from_euler("z", ego_yaw).as_matrix()
    world_from_ego[:2, 3] = e
    p = e + np.array([14.0, 9.0])
    ann = {
        "token": "a",
        "translation": [p[0], p[1], 1.0],
        "size": [2.0, 5.0, 1.8],
        "rotation": [math.cos(1.9 / 2), 0.0, 0.0, math.sin(1.9 / 2)],
    }
    row, _ = _box(None, ann, world_from_ego, np.linalg.inv(world_from_ego))
    c, s = math.cos(ego_yaw), math.sin(ego_yaw)
    local = np.array([[c, s], [-s, c]]) @ (p - e)
    expected = Polygon(devkit_bottom_corners(*local, (2.0, 5.0, 1.8), 1.9 - ego_yaw))
    ours = Polygon(box_corners(corridor_poses(row)))
    assert ours.symmetric_difference(expected).area < 1e-9
    assert ours.hausdorff_distance(expected) < 1e-9


def test_swept_hulls_equal_the_hull_of_the_union_of_devkit_footprints():
    agents = random_agents(np.random.default_rng(5), 150)
    agents[7] = np.nan
    for ours, agent in zip(swept_hulls(agents), agents, strict=True):
        expected = reference_corridor(agent)
        if expected is None:
            assert ours is None
            continue
        assert shapely.equals_exact(
            shapely.normalize(ours), shapely.normalize(expected), tolerance=1e-9
        )


def test_distances_equal_shapely_on_random_agents():
    agents = random_agents(np.random.default_rng(9), 200)
    expected = [reference_distance(EGO, a) for a in agents]
    d = corridor_distance(EGO, agents)
    np.testing.assert_allclose(d, expected, atol=1e-9)
    labels = relevance_labels(EGO, agents)
    np.testing.assert_array_equal(labels, np.nan_to_num(expected, nan=np.inf) <= D_MIN)
    assert 0 < labels.sum() < len(labels)


def test_a_u_turn_is_convexified_across_the_gap_between_its_legs():
    # The ego drives +x along y = 0, turns about (10, 4) and comes back along y = 8. Its boxes'
    # union is a U, open towards -x; a car parked between the legs is more than d_min from
    # every box, yet inside the hull: distance 0, relevant.
    yaw = np.r_[np.zeros(4), np.linspace(0, math.pi, 4), np.full(4, math.pi)][:STEPS]
    x = np.r_[np.arange(4) * 3.0, 10 + 4 * np.sin(yaw[4:8]), 10 - np.arange(1, 4) * 3.0]
    y = np.r_[np.zeros(4), 4 - 4 * np.cos(yaw[4:8]), np.full(3, 8.0)]
    ego = rows(x, y, yaw)
    parked = rows(2.0, 4.0, 0.0, 3.0, 1.5)
    union = unary_union([footprint(r) for r in ego])
    gap = union.distance(footprint(parked[0]))
    assert gap > D_MIN and reference_distance(ego, parked) == 0.0
    assert corridor_distance(ego, parked[None]) == pytest.approx([0.0], abs=1e-12)
    assert relevance_labels(ego, parked[None]).tolist() == [True]


@pytest.mark.parametrize("offset", [1e3, 1e4, 5e4])
def test_global_frame_coordinates_measure_as_the_ego_frame(offset):
    # The same scene moved by a rigid motion into a global frame (turned by 2.3 rad, shifted
    # by `offset`): shapely's distances in the ego frame, to float64 precision.
    agents = random_agents(np.random.default_rng(int(offset)), 60)
    expected = [reference_distance(EGO, a) for a in agents]

    def to_global(r):
        c, s = math.cos(2.3), math.sin(2.3)
        out = r.copy()
        out[..., 0] = c * r[..., 0] - s * r[..., 1] + offset
        out[..., 1] = s * r[..., 0] + c * r[..., 1] - 0.5 * offset
        out[..., 4] = r[..., 4] + 2.3
        return out

    np.testing.assert_allclose(
        corridor_distance(to_global(EGO), to_global(agents)), expected, atol=1e-8
    )


def test_float32_global_rows_are_measured_in_float64():
    # Rows rounded to float32 at 1e4 m sit on a 1-mm grid; from there on the geometry must be
    # float64: shapely on the rounded values, cast up, to 1e-9, not the mm of float32 maths.
    rng = np.random.default_rng(2)
    agents = (random_agents(rng, 80) + [8765.4, 4321.0, 0, 0, 0]).astype(np.float32)
    ego = (EGO + [8765.4, 4321.0, 0, 0, 0]).astype(np.float32)
    expected = [reference_distance(ego.astype(float), a.astype(float)) for a in agents]
    np.testing.assert_allclose(corridor_distance(ego, agents), expected, atol=1e-9)


def test_late_early_and_gapped_agents_sweep_only_the_steps_they_are_seen():
    # Agents crossing the ego's path at x = 14 heading +y at 3 m/s from y = -14: seen from
    # tau = 3 s only (late), until 1.5 s only (it left), with a gap (occluded 1-4 s), and the
    # last frame of a scene, where only tau = 0 is left for the ego and the agent alike. A
    # single NaN (here the yaw) makes a whole step absent.
    crossing = rows(14.0, -14 + 3 * T, math.pi / 2)
    late, early, gapped = crossing.copy(), crossing.copy(), crossing.copy()
    late[:6] = np.nan
    early[4:, 4] = np.nan
    gapped[2:9] = np.nan
    last_ego, last_agent = EGO.copy(), crossing.copy()
    last_ego[1:] = last_agent[1:] = np.nan
    agents = np.stack([crossing, late, early, gapped])
    expected = [reference_distance(EGO, a) for a in agents]
    np.testing.assert_allclose(corridor_distance(EGO, agents), expected, atol=1e-12)
    assert expected[0] == 0.0 and expected[2] > expected[0]
    last = corridor_distance(last_ego, last_agent[None])
    assert last == pytest.approx([reference_distance(last_ego, last_agent)], abs=1e-12)


def test_a_stationary_or_single_step_corridor_is_the_box_itself():
    parked = rows(6.0, 5.0, 0.8, 4.5, 1.8)
    once = np.full((STEPS, 5), np.nan)
    once[4] = parked[0]
    box_polygon = Polygon(devkit_bottom_corners(6.0, 5.0, (1.8, 4.5, 1.5), 0.8))
    for hull in swept_hulls(np.stack([parked, once])):
        assert hull.symmetric_difference(box_polygon).area < 1e-9
    expected = [reference_distance(EGO, a) for a in (parked, once)]
    np.testing.assert_allclose(corridor_distance(EGO, np.stack([parked, once])), expected)


def test_degenerate_boxes_sweep_the_segments_and_points_they_are():
    # A 0-wide stick turning as it moves, a 0 x 0 point moving diagonally, a parked point,
    # and a 0-long (across only) box: the hulls of segments and points.
    stick = rows(20 + T, 6 - T, np.linspace(0, 1.5, STEPS), 3.0, 0.0)
    point = rows(-8 + 2 * T, 7 + T, 0.0, 0.0, 0.0)
    dot = rows(25.0, -9.0, 0.3, 0.0, 0.0)
    across = rows(16 - T, -4.0, 0.2, 0.0, 2.5)
    agents = np.stack([stick, point, dot, across])
    expected = [reference_distance(EGO, a) for a in agents]
    np.testing.assert_allclose(corridor_distance(EGO, agents), expected, atol=1e-12)
    hulls = swept_hulls(agents)
    assert shapely.get_type_id(hulls[2]) == shapely.GeometryType.POINT
    assert shapely.get_type_id(hulls[1]) == shapely.GeometryType.LINESTRING


def test_the_relevance_threshold_includes_d_min_itself():
    # Eq. 2: relevant iff dist <= d_min. The parked ego spans y in [-1, 0]; a 0-wide stick at
    # y = 1.2 is exactly float(1.2) away; one a float step further is not relevant.
    ego = rows(0.0, -0.5, 0.0, 4.0, 1.0)
    at = rows(0.0, D_MIN, 0.0, 4.0, 0.0)
    beyond = rows(0.0, np.nextafter(D_MIN, 2.0), 0.0, 4.0, 0.0)
    assert reference_distance(ego, at) == D_MIN
    assert reference_distance(ego, beyond) > D_MIN
    assert relevance_labels(ego, np.stack([at, beyond])).tolist() == [True, False]


def test_overlapping_or_nested_corridors_are_at_distance_zero():
    # A bus whose corridor holds the ego's, and a pedestrian standing inside the ego's.
    bus = rows(3 * T - 1, 0.15 * T**2, np.linspace(0, 0.3, STEPS), 20.0, 4.0)
    pedestrian = rows(9.0, 0.5, 1.0, 0.5, 0.5)
    agents = np.stack([bus, pedestrian])
    assert [reference_distance(EGO, a) for a in agents] == [0.0, 0.0]
    assert corridor_distance(EGO, agents).tolist() == [0.0, 0.0]
    assert relevance_labels(EGO, agents).tolist() == [True, True]


def test_the_relevant_area_keeps_boxes_by_centre_distance_strictly_below_its_radius():
    # The ego at (1e4, 5e3) turned by 1 rad; boxes at global offsets from it. As the devkit's
    # class range (`ego_dist < max_dist`): the centre decides, the box may reach past the
    # radius, and a centre exactly on it is out; ground truth and predictions alike.
    e = np.array([1e4, 5e3])
    pose = {"translation": [*e, 0.0], "rotation": [math.cos(0.5), 0.0, 0.0, math.sin(0.5)]}
    radius = RelevantArea().radius
    inside = e + 19.0 * np.array([math.cos(2.0), math.sin(2.0)])  # its 4-m length reaches 21
    on = e + [radius, 0.0]
    gts = [box("s0", *inside, yaw=2.0, relevant=True), box("s0", *on, relevant=False)]
    preds = [box("s0", *inside, yaw=2.0, score=0.9), box("s0", *on, score=0.8)]
    gt = {"meta": {}, "ego_poses": {"s0": pose}, "results": {"s0": gts}}
    pred = {"meta": {}, "results": {"s0": preds}}
    footprint_in = Polygon(devkit_bottom_corners(*inside, (2, 4, 1.5), 2.0))
    assert Point(e).hausdorff_distance(footprint_in) > radius
    assert math.hypot(*(on - e)) == radius and math.hypot(*(inside - e)) < radius
    ra = relevant_area_metrics(load_pair(gt, pred))
    assert ra["num_gt"] == 1 and ra["num_pred"] == 1
    assert ra["mean_dist_aps"]["car"] == pytest.approx(1.0)
