"""The synthetic driving world: an ego on a road layout among agents of the ten classes.

`simulate_world` draws one scene from a random generator: the road layout, the ego's speed
profile, and agents placed where they belong (parked cars in parking strips, traffic in the
lanes, cyclists in bike lanes, pedestrians on sidewalks and crosswalks, cones and barriers
around roadworks). Everything moves on a 20 Hz grid; keyframes are every tenth step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sparsekit.data import motion
from sparsekit.data.agents import CLASS_SIZES, EGO_SIZE, Agent
from sparsekit.data.placement import (
    Placer,
    choose,
    place_buildings,
    place_cross_traffic,
    place_crosswalk,
    place_cyclists,
    place_lane_traffic,
    place_oncoming,
    place_parking,
    place_roadworks,
    place_sidewalks,
)
from sparsekit.data.roads import LANE_CENTRE, ROAD_HALF, RoadLayout, generate_layout

__all__ = ["CLASS_SIZES", "EGO_SIZE", "Agent", "World", "simulate_world"]


@dataclass
class World:
    """One simulated scene.

    Attributes:
        layout: the roads.
        times: `[T]` seconds from the first keyframe.
        keyframes: number of keyframes (labelled ones plus the 5 s future).
        ego_xy: `[T, 2]` global position of the ego frame's origin.
        ego_yaw: `[T]` global heading of the ego.
        agents: the annotated objects.
        buildings: `[S, 7]` unannotated scenery boxes `[x, y, yaw, l, w, h, style]`.
    """

    layout: RoadLayout
    times: np.ndarray
    keyframes: int
    ego_xy: np.ndarray
    ego_yaw: np.ndarray
    agents: list[Agent]
    buildings: np.ndarray


def _ego_speed(rng: np.random.Generator, t: np.ndarray) -> np.ndarray:
    u = rng.random()
    if u < 0.12:
        return np.zeros_like(t)
    if u < 0.27:
        return motion.stop_at(t, rng.uniform(4, 10), rng.uniform(3, t[-1]))
    if u < 0.37:
        return motion.start_at(t, rng.uniform(5, 10), rng.uniform(0, 6))
    return motion.cruise(t, rng.uniform(4, 12), rng.uniform(-0.4, 0.4))


def simulate_world(rng: np.random.Generator, keyframes: int, density: float = 1.0) -> World:
    """One scene of `keyframes` keyframes (2 Hz) drawn from `rng`."""
    t = motion.time_grid(keyframes)
    ego_speed = _ego_speed(rng, t)
    ego_start = 60.0
    ego_s = ego_start + motion.distance(ego_speed)
    start = rng.uniform(-2000, 2000, size=2)
    layout = generate_layout(rng, start, rng.uniform(-np.pi, np.pi), ego_s[-1] + 160, ego_start)
    route = layout.route
    ego_xy, ego_yaw = motion.follow(route, ego_s, -LANE_CENTRE)

    p = Placer(rng, layout, t)
    lo, hi = ego_start - 50, ego_s[-1] + 90
    if rng.random() < 0.75 * min(density, 1.3):
        place_roadworks(p, route, int(rng.choice([-1, 1])), rng.uniform(ego_start - 10, hi - 40))
    for side in (-1, 1):
        place_parking(p, route, side, lo, hi, density)
    place_lane_traffic(p, route, ego_s, density)
    place_oncoming(p, route, lo, hi, density)
    place_cyclists(p, route, lo, hi, density)
    place_sidewalks(p, route, lo, hi, density)
    for k, s in enumerate(layout.crossing_s):
        for offset in (-(ROAD_HALF + 2.5), ROAD_HALF + 2.5):
            place_crosswalk(p, route, s + offset, int(rng.poisson(1.2 * density)))
        place_cross_traffic(p, route, ego_s, k)
    if rng.random() < 0.6:
        place_crosswalk(p, route, rng.uniform(ego_start + 15, hi - 20), 1 + int(rng.poisson(0.5)))
    for _ in range(rng.poisson(1.0 * density)):
        s, side = rng.uniform(lo, hi), int(rng.choice([-1, 1]))
        if p.free("bike", side, s - 1, s + 1):
            p.add(
                choose(rng, {"traffic_cone": 0.6, "barrier": 0.4}),
                route,
                s,
                side * (ROAD_HALF - 0.5),
                kind="static",
                yaw_offset=np.pi / 2,
            )
    buildings = place_buildings(rng, layout, lo - 40, hi + 60)
    return World(layout, t, keyframes, ego_xy, ego_yaw, p.agents, buildings)
