"""`corridor_distance` is the distance between swept-box convex hulls, box by box in shapely."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
from shapely.geometry import Polygon
from shapely.ops import unary_union

from sparsekit.errors import UserError
from sparsekit.eval.corridor import corridor_distance


def loop_distance(ego, agent):
    """One shapely polygon per box, their union's hull, one distance at a time."""

    def hull(poses):
        polys = []
        for x, y, length, width, yaw in poses:
            if np.isnan([x, y, length, width, yaw]).any():
                continue
            c, s = math.cos(yaw), math.sin(yaw)
            corners = [
                (x + c * dx - s * dy, y + s * dx + c * dy)
                for dx, dy in (
                    (length / 2, width / 2),
                    (length / 2, -width / 2),
                    (-length / 2, -width / 2),
                    (-length / 2, width / 2),
                )
            ]
            polys.append(Polygon(corners))
        return unary_union(polys).convex_hull if polys else None

    a, e = hull(agent), hull(ego)
    return math.nan if a is None or e is None else a.distance(e)


def straight(x0, y0, vx, vy, length=4.0, width=2.0, steps=11, dt=0.5):
    t = np.arange(steps) * dt
    yaw = math.atan2(vy, vx) if vx or vy else 0.0
    return np.stack(
        [
            x0 + vx * t,
            y0 + vy * t,
            np.full(steps, length),
            np.full(steps, width),
            np.full(steps, yaw),
        ],
        axis=1,
    )


def test_parallel_boxes_at_a_known_gap():
    ego = straight(0, 0, 5, 0)  # occupies y in [-1, 1]
    agent = straight(0, 4.5, 5, 0)  # y in [3.5, 5.5]: 2.5 m away
    assert corridor_distance(ego, agent[None]) == pytest.approx([2.5])


def test_gap_ahead_along_the_path():
    ego = straight(0, 0, 2, 0)  # x up to 10 + 2 = 12
    agent = straight(20, 0, 0, 0)  # parked, x from 18
    assert corridor_distance(ego, agent[None]) == pytest.approx([6.0])


def test_crossing_paths_give_zero():
    ego = straight(-20, 0, 8, 0)
    agent = straight(0, -20, 0, 8)
    assert corridor_distance(ego, agent[None]) == pytest.approx([0.0])


def test_absent_timesteps_are_ignored_and_an_absent_agent_is_nan():
    ego = straight(0, 0, 5, 0)
    agent = straight(0, 4.5, 5, 0)
    agent[5:] = np.nan
    agent[0, 2] = np.nan  # one NaN makes the whole row absent
    gone = np.full_like(agent, np.nan)
    d = corridor_distance(ego, np.stack([agent, gone]))
    assert d[0] == pytest.approx(2.5) and math.isnan(d[1])


def test_distances_equal_shapely_box_by_box_on_random_agents():
    rng = np.random.default_rng(0)
    n, steps = 200, 11
    ego = straight(0, 0, 6, 0.5)
    start = rng.uniform(-40, 40, (n, 1, 2))
    vel = rng.normal(0, 4, (n, 1, 2))
    t = np.arange(steps)[None, :, None] * 0.5
    agents = np.concatenate(
        [
            start + vel * t,
            np.broadcast_to(rng.uniform(0.3, 6, (n, 1, 2)), (n, steps, 2)),
            rng.uniform(-math.pi, math.pi, (n, steps, 1)),
        ],
        axis=2,
    )
    agents[rng.random((n, steps)) < 0.2] = np.nan
    d = corridor_distance(ego, agents)
    expected = [loop_distance(ego, a) for a in agents]
    np.testing.assert_allclose(d, expected, atol=1e-9)
    assert (d == 0).any() and (d > 5).any()


def test_shapes_are_checked():
    with pytest.raises(UserError, match=r"give \(N, 11, 5\)"):
        corridor_distance(straight(0, 0, 1, 0), np.zeros((3, 10, 5)))


def test_the_hull_is_shapely_geometry():
    from sparsekit.eval.corridor import swept_hulls

    hull = swept_hulls(straight(0, 0, 1, 0)[None])[0]
    assert shapely.get_type_id(hull) == shapely.GeometryType.POLYGON
    assert hull.area == pytest.approx(2.0 * (4.0 + 5.0))


def test_an_ego_without_any_valid_timestep_gives_nan_for_every_agent():
    d = corridor_distance(np.full((11, 5), np.nan), straight(0, 0, 1, 0)[None].repeat(2, 0))
    assert np.isnan(d).all() and d.shape == (2,)
