"""Future interaction corridors against hand-computed geometry (SToRe3D eqs. 1-2).

Every expected number below is derived by hand in the comments. Boxes are `[x, y, length,
width, yaw]`: the length lies along the heading, yaw is counter-clockwise from +x.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
from shapely import affinity
from shapely.geometry import box as axis_box
from shapely.ops import unary_union

from sparsekit.data.agents import EGO_SIZE
from sparsekit.errors import UserError
from sparsekit.eval.corridor import box_corners, corridor_distance, swept_hulls
from sparsekit.eval.relevance import (
    HORIZON_STEPS,
    relevance_labels,
    sample_corridor_distance,
    sample_corridors,
)


def parked(x, y, length=4.0, width=2.0, yaw=0.0):
    """`(11, 5)` the same box at every keyframe."""
    return np.tile([x, y, length, width, yaw], (HORIZON_STEPS, 1)).astype(float)


def driving_x(speed, length=4.0, width=2.0):
    """`(11, 5)` a box heading +x from the origin at `speed` m/s, keyframes 0.5 s apart."""
    t = np.arange(HORIZON_STEPS) * 0.5
    return np.stack([speed * t, 0 * t, 0 * t + length, 0 * t + width, 0 * t], axis=1)


def d(ego, *agents):
    return corridor_distance(ego, np.stack(agents))


# The ego used by most tests: 4 x 2 heading +x at 2 m/s, centres x = 0 .. 10; its corridor is
# the rectangle x in [-2, 12], y in [-1, 1].
EGO = driving_x(2.0)


def test_box_corners_of_a_box_turned_by_30_degrees():
    # l = 4, w = 2 at the origin, yaw 30 deg: heading (c, s) = (sqrt3/2, 1/2), left (-s, c).
    # Front left = 2 (c, s) + 1 (-s, c) = (sqrt3 - 1/2, 1 + sqrt3/2); the others by symmetry.
    r3 = math.sqrt(3.0)
    expected = [
        [r3 - 0.5, 1 + r3 / 2],  # front left
        [r3 + 0.5, 1 - r3 / 2],  # front right
        [-r3 + 0.5, -1 - r3 / 2],  # rear right
        [-r3 - 0.5, -1 + r3 / 2],  # rear left
    ]
    corners = box_corners(np.array([0.0, 0.0, 4.0, 2.0, math.pi / 6]))
    np.testing.assert_allclose(corners, expected, atol=1e-12)


def test_a_box_turned_90_degrees_beside_a_straight_corridor():
    # Agent 4 x 2 at (5, 4) heading +y: x in [4, 6], y in [2, 6]. The corridor's edge is y = 1,
    # so the gap is 1.0. Length taken across the heading would give y in [3, 5] and 2.0.
    assert d(EGO, parked(5, 4, yaw=math.pi / 2)) == pytest.approx([1.0], abs=1e-12)


def test_a_box_turned_90_degrees_ahead_of_the_corridor():
    # Agent 4 x 2 at (14.5, 0) heading +y: x in [13.5, 15.5]; the corridor ends at x = 12.
    assert d(EGO, parked(14.5, 0, yaw=math.pi / 2)) == pytest.approx([1.5], abs=1e-12)


def test_a_box_touching_the_corridor_edge_is_at_distance_zero():
    # Side by side: the agent's y in [1, 3] shares the edge y = 1. A 2 x 2 square turned 45
    # deg at (12 + sqrt2, 0) touches the corridor's front x = 12 with one vertex only.
    square = parked(12 + math.sqrt(2), 0, length=2.0, width=2.0, yaw=math.pi / 4)
    np.testing.assert_allclose(d(EGO, parked(5, 2), square), [0.0, 0.0], atol=1e-12)


def test_a_box_inside_the_corridor_is_at_distance_zero_not_its_gap_to_the_boundary():
    # 1 x 0.5 at (5, 0) lies inside x in [-2, 12], y in [-1, 1]: 0, not the 0.75 to the edge.
    # Likewise the ego's corridor inside a bus's: 0 both ways.
    bus = parked(5, 0, length=20.0, width=4.0)
    np.testing.assert_allclose(d(EGO, parked(5, 0, 1.0, 0.5), bus), [0.0, 0.0], atol=0)


def test_an_l_shaped_turn_is_convexified_into_its_inner_corner():
    # The ego (4 x 2) drives +x from (0, 0) to (10, 0) in 2.5 s, then +y to (10, 10), heading
    # 0 then 90 deg. Its boxes span x in [-2, 12] x y in [-1, 1] and x in [9, 11] x y in
    # [0, 12]; their hull is (-2,-1) (12,-1) (12,1) (11,12) (9,12) (-2,1), whose upper-left
    # edge lies on y = x + 3. A 1 x 1 box at (5, 5) sits in the inner corner: inside the hull
    # (distance 0) though 3.5 m from every box. A 1 x 1 box at (0, 8) is outside: its corner
    # (0.5, 7.5) is |0.5 - 7.5 + 3| / sqrt2 = 2 sqrt2 from that edge (and projects inside it).
    ego = np.zeros((HORIZON_STEPS, 5))
    ego[:, 2:4] = [4.0, 2.0]
    ego[:6, 0] = np.arange(6) * 2.0
    ego[6:, 0] = 10.0
    ego[6:, 1] = np.arange(1, 6) * 2.0
    ego[6:, 4] = math.pi / 2
    corner, outside = parked(5, 5, 1.0, 1.0), parked(0, 8, 1.0, 1.0)
    np.testing.assert_allclose(d(ego, corner, outside), [0.0, 2 * math.sqrt(2)], atol=1e-12)
    # Shoelace over the six vertices: (2 + 12) + (12 + 12) + (144 - 11) + (132 - 108)
    # + (9 + 24) + (2 + 2) = 232, so the area is 116; the boxes' union covers 28 + 24 - 2 = 50.
    hull = swept_hulls(ego[None])[0]
    assert hull.area == pytest.approx(116.0)
    assert relevance_labels(ego, np.stack([corner, outside])).tolist() == [True, False]


def test_a_diagonal_corridor_and_a_zero_size_agent():
    # Ego 4 x 2 heading 45 deg, 1 m per keyframe along u = (1, 1)/sqrt2: centres at s = 0 .. 10
    # along u, so the corridor spans s in [-2, 12] and 1 m either side. A point agent
    # (0 x 0 box) at s = 5, 5 m to the left, i.e. 5 (1,1)/sqrt2 + 5 (-1,1)/sqrt2 = (0, 5 sqrt2):
    # 5 - 1 = 4 from the corridor.
    s = np.arange(HORIZON_STEPS) * 1.0
    u = np.array([1.0, 1.0]) / math.sqrt(2)
    ego = np.concatenate(
        [s[:, None] * u, np.tile([4.0, 2.0, math.pi / 4], (HORIZON_STEPS, 1))], axis=1
    )
    point = parked(0, 5 * math.sqrt(2), 0.0, 0.0)
    assert d(ego, point) == pytest.approx([4.0], abs=1e-12)


def test_a_stationary_ego_sweeps_a_single_rectangle():
    # Parked ego 4 x 2: its hull is its own box, area 8; an agent whose y starts at 2.25 is
    # 1.25 away: relevant at d_min = 1.25 (inclusive), not at the default 1.2.
    ego = parked(0, 0)
    hull = swept_hulls(ego[None])[0]
    assert shapely.get_type_id(hull) == shapely.GeometryType.POLYGON and hull.area == 8.0
    agents = np.stack([parked(0, 3.25)])
    assert corridor_distance(ego, agents).tolist() == [1.25]
    assert relevance_labels(ego, agents, margin=1.25).tolist() == [True]
    assert relevance_labels(ego, agents).tolist() == [False]


def test_collinear_degenerate_corridors_still_measure():
    # A 0 x 0 agent sliding from (20, 5) to (30, 5): its hull is a segment; nearest to the
    # corridor's corner (12, 1) is (20, 5): sqrt(8^2 + 4^2) = sqrt80. A 2-m-long 0-wide one
    # parked across at (14, 0) heading +y: the segment x = 14, y in [-1, 1]: 2 m ahead.
    slide = parked(20, 5, 0.0, 0.0)
    slide[:, 0] = 20 + np.arange(HORIZON_STEPS)
    stick = parked(14, 0, 2.0, 0.0, math.pi / 2)
    np.testing.assert_allclose(d(EGO, slide, stick), [math.sqrt(80), 2.0], atol=1e-12)


def test_both_ends_of_the_horizon_count():
    # tau = 0: an agent beside the ego now (y from 2, gap 1.0) that drives off at 4 m/s.
    # tau = H: a parked agent whose rear is x = 12.5; the ego's last box (centre 10) reaches
    # x = 12, so 0.5 with the 5-s pose and 1.5 without it.
    leaving = parked(0, 3)
    leaving[:, 1] = 3 + 4 * np.arange(HORIZON_STEPS) * 0.5
    ahead = parked(14.5, 0)
    np.testing.assert_allclose(d(EGO, leaving, ahead), [1.0, 0.5], atol=1e-12)
    assert relevance_labels(EGO, np.stack([leaving, ahead])).tolist() == [True, True]


def test_distances_do_not_depend_on_the_bev_frame():
    # Moving ego and agents together by one rigid motion (turn by 2 rad about the origin,
    # then shift by (1000, -500)) moves both corridors alike: the distances stay.
    rng = np.random.default_rng(3)
    agents = np.concatenate(
        [
            rng.uniform(-30, 30, (50, HORIZON_STEPS, 2)),
            np.broadcast_to(rng.uniform(0.5, 8, (50, 1, 2)), (50, HORIZON_STEPS, 2)),
            rng.uniform(-4, 4, (50, HORIZON_STEPS, 1)),
        ],
        axis=2,
    )

    def move(poses):
        c, s = math.cos(2.0), math.sin(2.0)
        out = poses.copy()
        out[..., 0] = c * poses[..., 0] - s * poses[..., 1] + 1000
        out[..., 1] = s * poses[..., 0] + c * poses[..., 1] - 500
        out[..., 4] = poses[..., 4] + 2.0
        return out

    np.testing.assert_allclose(
        corridor_distance(move(EGO), move(agents)), corridor_distance(EGO, agents), atol=1e-9
    )


def test_distances_equal_shapely_reference_polygons():
    # Each box from shapely itself (an axis box turned about its centre), the union of an
    # object's boxes, its convex hull, one distance at a time.
    def reference(poses):
        boxes = [
            affinity.rotate(
                axis_box(x - length / 2, y - width / 2, x + length / 2, y + width / 2),
                yaw,
                origin=(x, y),
                use_radians=True,
            )
            for x, y, length, width, yaw in poses
            if np.isfinite([x, y, length, width, yaw]).all()
        ]
        return unary_union(boxes).convex_hull

    rng = np.random.default_rng(7)
    n = 100
    t = np.arange(HORIZON_STEPS)[None, :, None] * 0.5
    agents = np.concatenate(
        [
            rng.uniform(-30, 30, (n, 1, 2)) + rng.normal(0, 4, (n, 1, 2)) * t,
            np.broadcast_to(rng.uniform(0.3, 12, (n, 1, 2)), (n, HORIZON_STEPS, 2)),
            rng.uniform(-math.pi, math.pi, (n, HORIZON_STEPS, 1)),
        ],
        axis=2,
    )
    agents[rng.random((n, HORIZON_STEPS)) < 0.2] = np.nan
    agents[0] = np.nan
    ego = EGO.copy()
    ego[:, 4] = np.linspace(0, 0.8, HORIZON_STEPS)
    ego_hull = reference(ego)
    expected = [math.nan] + [reference(a).distance(ego_hull) for a in agents[1:]]
    np.testing.assert_allclose(corridor_distance(ego, agents), expected, atol=1e-9)


def test_the_ego_footprint_is_its_box_centred_at_its_pose():
    # The ego's 4.08 x 1.73 box is centred at its pose: parked heading +x it spans x in
    # [-2.04, 2.04]. Agents 4 x 2 parked on its axis at x = 5.04 (rear 3.04) and x = -5.04
    # (front -3.04): both 1.0 away. Heading +y instead, the box spans y in [-2.04, 2.04] and
    # x in [-0.865, 0.865]: an agent heading +y at y = 5.04 is 1.0 away, one at x = 2.865
    # (its left side at 1.865) too.
    assert EGO_SIZE == (4.08, 1.73)
    boxes = np.zeros((2, 9))
    boxes[:, 3:5] = [4.0, 2.0]
    agents = np.stack([np.tile([5.04, 0.0, 0.0], (11, 1)), np.tile([-5.04, 0.0, 0.0], (11, 1))])
    ego_x = np.zeros((11, 3))
    np.testing.assert_allclose(sample_corridor_distance(boxes, agents, ego_x), [1.0, 1.0])
    ego_y = np.tile([0.0, 0.0, math.pi / 2], (11, 1))
    beside = np.stack(
        [np.tile([0.0, 5.04, math.pi / 2], (11, 1)), np.tile([2.865, 0.0, math.pi / 2], (11, 1))]
    )
    np.testing.assert_allclose(sample_corridor_distance(boxes, beside, ego_y), [1.0, 1.0])
    ego, _ = sample_corridors(boxes, agents, ego_y)
    np.testing.assert_allclose(ego[0], [0.0, 0.0, 4.08, 1.73, math.pi / 2], atol=1e-12)


def test_futures_missing_at_the_end_of_a_scene_shorten_both_corridors():
    # The scene ends after tau = 2.5 s: the ego (centre at x = 2 tau, front at 2 tau + 2.04)
    # reaches x = 5 + 2.04 = 7.04, not 12.04. A car parked with its rear at x = 9.04 is 2.0
    # away; the absent rows take no part.
    t = np.arange(HORIZON_STEPS) * 0.5
    ego = np.stack([2 * t, 0 * t, 0 * t], axis=1)
    ego[6:] = np.nan
    agent = np.tile([11.04, 0.0, 0.0], (1, 11, 1))
    agent[:, 6:] = np.nan
    boxes = np.zeros((1, 9))
    boxes[0, 3:5] = [4.0, 2.0]
    np.testing.assert_allclose(sample_corridor_distance(boxes, agent, ego), [2.0])
    corridor, _ = sample_corridors(boxes, agent, ego)
    assert np.isnan(corridor[6:]).all() and np.isfinite(corridor[:6]).all()


def test_an_agent_never_observed_is_nan_and_not_relevant():
    gone = np.full((HORIZON_STEPS, 5), np.nan)
    assert np.isnan(d(EGO, gone)).all()
    assert relevance_labels(EGO, gone[None]).tolist() == [False]


@pytest.mark.parametrize(
    ("where", "value", "key"),
    [(0, math.inf, r"agents\[0, 3\]"), (2, -1.0, r"agents\[0, 3\]"), (3, -0.5, r"agents\[0, 3\]")],
)
def test_infinite_values_and_negative_sizes_are_user_errors(where, value, key):
    agent = parked(5, 5)
    agent[3, where] = value
    with pytest.raises(UserError, match=key):
        d(EGO, agent)
    ego = EGO.copy()
    ego[0, where] = value
    with pytest.raises(UserError, match=r"ego\[0\]"):
        d(ego, parked(5, 5))


@pytest.mark.parametrize("margin", [-0.1, math.nan, math.inf])
def test_a_margin_that_is_not_a_finite_distance_is_a_user_error(margin):
    with pytest.raises(UserError, match="margin"):
        relevance_labels(EGO, parked(5, 5)[None], margin=margin)
