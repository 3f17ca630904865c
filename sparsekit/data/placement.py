"""Where agents go in a synthetic scene, and how they move there.

Parked cars in parking strips, traffic in the lanes with gaps that never close, cyclists in
bike lanes, pedestrians on sidewalks and crosswalks, cones and barriers around roadworks,
cross traffic at junctions, and buildings along the streets.
"""

from __future__ import annotations

import numpy as np

from sparsekit.classes import DETECTION_CLASSES
from sparsekit.data import motion
from sparsekit.data.agents import CLASS_SIZES, Agent
from sparsekit.data.roads import (
    BIKE_CENTRE,
    LANE,
    LANE_CENTRE,
    PARKING_CENTRE,
    ROAD_HALF,
    SIDEWALK,
    Polyline,
    RoadLayout,
)


class Placer:
    """Places agents along the route, remembering which stretches of each strip are taken."""

    def __init__(self, rng: np.random.Generator, layout: RoadLayout, t: np.ndarray) -> None:
        self.rng, self.layout, self.t = rng, layout, t
        self.agents: list[Agent] = []
        self.taken: dict[tuple[str, int], list[tuple[float, float]]] = {}

    def size(self, name: str) -> np.ndarray:
        jitter = self.rng.uniform(0.9, 1.1, size=3)
        if name in ("traffic_cone", "barrier"):
            jitter = self.rng.uniform(0.97, 1.03, size=3)
        return np.array(CLASS_SIZES[name]) * jitter

    def free(self, strip: str, side: int, lo: float, hi: float, margin: float = 3.0) -> bool:
        if self.layout.near_crossing(np.array([lo, hi]), margin).any():
            return False
        return all(hi <= a or lo >= b for a, b in self.taken.get((strip, side), []))

    def take(self, strip: str, side: int, lo: float, hi: float) -> None:
        self.taken.setdefault((strip, side), []).append((lo, hi))

    def add(
        self,
        name: str,
        path: Polyline,
        s: np.ndarray | float,
        d: float,
        *,
        kind: str,
        reverse: bool = False,
        size: np.ndarray | None = None,
        yaw_offset: float = 0.0,
    ) -> Agent:
        s = np.broadcast_to(np.asarray(s, dtype=np.float64), self.t.shape)
        xy, yaw = motion.follow(path, s, d, reverse)
        speed = np.hypot(*motion.velocity(xy).T)
        agent = Agent(
            DETECTION_CLASSES.index(name),
            self.size(name) if size is None else size,
            xy,
            yaw + yaw_offset,
            speed,
            kind,
            int(self.rng.integers(1 << 30)),
        )
        self.agents.append(agent)
        return agent


def choose(rng: np.random.Generator, weights: dict[str, float]) -> str:
    names = list(weights)
    p = np.array([weights[n] for n in names])
    return names[int(rng.choice(len(names), p=p / p.sum()))]


def place_roadworks(p: Placer, route: Polyline, side: int, lo: float) -> None:
    """Cones along the lane edge, barriers at the kerb, and a construction vehicle inside."""
    rng = p.rng
    hi = lo + rng.uniform(20, 35)
    if not p.free("parking", side, lo, hi) or not p.free("bike", side, lo, hi):
        return
    p.take("parking", side, lo, hi)
    p.take("bike", side, lo, hi)
    for s in np.arange(lo, hi, rng.uniform(2.5, 4.0)):
        p.add("traffic_cone", route, s, side * (LANE + 0.25), kind="static")
    for s in np.arange(lo + 1.5, hi - 1.0, 2.7):
        p.add("barrier", route, s, side * (ROAD_HALF - 0.4), kind="static", yaw_offset=np.pi / 2)
    name = choose(rng, {"construction_vehicle": 0.7, "truck": 0.2, "trailer": 0.1})
    size = p.size(name)
    if size[0] < hi - lo - 4:
        s = rng.uniform(lo + 2 + size[0] / 2, hi - 2 - size[0] / 2)
        p.add(name, route, s, side * (LANE + 1.7), kind="parked", reverse=side > 0, size=size)


def place_parking(
    p: Placer, route: Polyline, side: int, lo: float, hi: float, density: float
) -> None:
    rng, s = p.rng, lo + p.rng.uniform(0, 6)
    # Rarer classes are over-represented relative to real streets: every class counts
    # equally in mAP, so each needs enough examples to be learnt in a short run.
    weights = {
        "car": 0.7,
        "truck": 0.1,
        "trailer": 0.07,
        "bus": 0.05,
        "construction_vehicle": 0.08,
    }
    while s < hi:
        name = choose(rng, weights)
        size = p.size(name)
        if rng.random() < min(0.9, 0.45 * density) and p.free("parking", side, s, s + size[0]):
            p.take("parking", side, s, s + size[0])
            yaw_noise = rng.normal(0, 0.03)
            p.add(
                name,
                route,
                s + size[0] / 2,
                side * PARKING_CENTRE + rng.normal(0, 0.1),
                kind="parked",
                reverse=side > 0,
                size=size,
                yaw_offset=yaw_noise,
            )
            s += size[0] + rng.uniform(0.8, 3.0)
        else:
            s += rng.uniform(3, 12)


def place_lane_traffic(p: Placer, route: Polyline, ego_s: np.ndarray, density: float) -> None:
    """Vehicles ahead of and behind the ego in its lane, with gaps that never close."""
    rng, t = p.rng, p.t
    ego_speed = np.gradient(ego_s, motion.DT)
    weights = {
        "car": 0.6,
        "truck": 0.12,
        "bus": 0.12,
        "motorcycle": 0.12,
        "construction_vehicle": 0.04,
    }
    for direction in (1, -1):
        s_prev, dv_prev, len_prev = ego_s[0], 0.0, 4.1
        for _ in range(rng.poisson(1.6 * density)):
            name = choose(rng, weights)
            size = p.size(name)
            gap = rng.uniform(10, 40)
            s0 = s_prev + direction * ((len_prev + size[0]) / 2 + gap)
            # The leader of a pair may not be slower than this bound, or the gap would close.
            bound = (gap - 5.0) / t[-1]
            dv = rng.uniform(-1.5, 2.0)
            dv = max(dv, dv_prev - bound) if direction > 0 else min(dv, dv_prev + bound)
            s = s0 + motion.distance(np.clip(ego_speed + dv, 0, None))
            kind = "riding" if name == "motorcycle" else "driving"
            p.add(name, route, s, -LANE_CENTRE, kind=kind, size=size)
            s_prev, dv_prev, len_prev = s0, dv, size[0]


def place_oncoming(p: Placer, route: Polyline, lo: float, hi: float, density: float) -> None:
    rng, t = p.rng, p.t
    speed = motion.cruise(t, rng.uniform(5, 13), rng.uniform(-0.3, 0.3))
    weights = {"car": 0.6, "truck": 0.12, "bus": 0.12, "motorcycle": 0.12, "trailer": 0.04}
    s = hi + rng.uniform(0, 60)
    while s > lo:
        if rng.random() < min(0.9, 0.5 * density):
            name = choose(rng, weights)
            kind = "riding" if name == "motorcycle" else "driving"
            p.add(name, route, s - motion.distance(speed), LANE_CENTRE, kind=kind, reverse=True)
        s -= rng.uniform(15, 50)


def place_cyclists(p: Placer, route: Polyline, lo: float, hi: float, density: float) -> None:
    rng, t = p.rng, p.t
    for side in (-1, 1):
        if p.taken.get(("bike", side)):
            continue  # roadworks close this bike lane
        speed = motion.cruise(t, rng.uniform(2.5, 6), 0.0)
        for _ in range(rng.poisson(1.2 * density)):
            s0 = rng.uniform(lo, hi)
            s = s0 - side * motion.distance(speed)
            size = p.size("bicycle") if rng.random() < 0.8 else p.size("motorcycle")
            name = "bicycle" if size[0] < 1.9 else "motorcycle"
            p.add(name, route, s, side * BIKE_CENTRE, kind="riding", reverse=side > 0, size=size)


def place_sidewalks(p: Placer, route: Polyline, lo: float, hi: float, density: float) -> None:
    rng, t = p.rng, p.t
    for side in (-1, 1):
        for _ in range(rng.poisson(5 * density)):
            s0, d = rng.uniform(lo, hi), side * (ROAD_HALF + rng.uniform(1.7, SIDEWALK - 0.4))
            if rng.random() < 0.35:
                speed = np.zeros_like(t)
            else:
                speed = motion.cruise(t, rng.uniform(0.8, 1.7), 0.0) * rng.choice([-1, 1])
            p.add(
                "pedestrian",
                route,
                s0 + motion.distance(speed),
                d,
                kind="walking",
                reverse=bool(speed[0] < 0),
            )
        for _ in range(rng.poisson(0.8 * density)):
            s0 = rng.uniform(lo, hi)
            if not p.free("kerb", side, s0 - 0.5, s0 + 0.5):
                continue
            p.take("kerb", side, s0 - 0.5, s0 + 0.5)
            name = "bicycle" if rng.random() < 0.6 else "motorcycle"
            size = p.size(name)
            size[2] *= 0.8 if name == "bicycle" else 0.75  # no rider
            p.add(
                name,
                route,
                s0,
                side * (ROAD_HALF + 0.15 + size[0] / 2),
                kind="parked",
                size=size,
                yaw_offset=side * np.pi / 2,
            )


def place_crosswalk(p: Placer, route: Polyline, s: float, count: int) -> None:
    """Pedestrians crossing the route at arc length `s`, some waiting at the kerb first."""
    rng, t = p.rng, p.t
    centre, heading = route.pose(np.array(s))
    normal = np.array([-np.sin(heading), np.cos(heading)])
    half = ROAD_HALF + 1.2
    line = Polyline(centre + np.linspace(-half, half, 50)[:, None] * normal)
    for i in range(count):
        speed = rng.uniform(0.9, 1.6)
        t0 = rng.uniform(-line.length / speed, t[-1] - 1.0)
        walked = np.clip(speed * (t - t0), 0, line.length)
        reverse = bool(rng.random() < 0.5)
        along = line.length - walked if reverse else walked
        p.add("pedestrian", line, along, (i - count / 2) * 0.8, kind="walking", reverse=reverse)


def place_cross_traffic(p: Placer, route: Polyline, ego_s: np.ndarray, k: int) -> None:
    """Traffic on the k-th crossing street: waiting at the stop line, or passing while the
    ego is far from the junction."""
    rng, t, layout = p.rng, p.t, p.layout
    street, s_junction = layout.crossings[k], layout.crossing_s[k]
    mid = street.length / 2
    for reverse in (False, True):
        d = LANE_CENTRE if reverse else -LANE_CENTRE
        sign = -1 if reverse else 1
        for q in range(rng.integers(0, 3)):
            name = choose(rng, {"car": 0.8, "truck": 0.1, "bus": 0.1})
            size = p.size(name)
            v = rng.uniform(6, 11)
            s0 = mid - sign * rng.uniform(30, 80)
            s = s0 + sign * v * t
            at_junction = np.abs(s - mid) < ROAD_HALF + size[0]
            if at_junction.any() and (np.abs(ego_s[at_junction] - s_junction) < 30).any():
                s = np.full_like(t, mid - sign * (ROAD_HALF + 2.5 + size[0] / 2 + q * 7.0))
            p.add(name, street, s, d, kind="driving", reverse=reverse, size=size)
        for _ in range(rng.poisson(1.0)):
            s0 = mid + rng.choice([-1, 1]) * rng.uniform(ROAD_HALF + 8, 60)
            p.add("car", street, s0, -sign * PARKING_CENTRE, kind="parked", reverse=reverse)


def place_buildings(
    rng: np.random.Generator, layout: RoadLayout, lo: float, hi: float
) -> np.ndarray:
    rows = []
    for street, skip in [(layout.route, layout.crossing_s)] + [
        (c, [c.length / 2]) for c in layout.crossings
    ]:
        clear = ROAD_HALF + SIDEWALK + 2
        s_lo, s_hi = (lo, hi) if street is layout.route else (0.0, street.length)
        for side in (-1, 1):
            s = s_lo + rng.uniform(0, 5)
            while s < s_hi:
                length, depth = rng.uniform(8, 16), rng.uniform(8, 16)
                if all(abs(s + length / 2 - c) > clear + length / 2 for c in skip):
                    d = side * (ROAD_HALF + SIDEWALK + 0.8 + depth / 2)
                    xy, h = street.pose(np.array(s + length / 2), d)
                    rows.append([*xy, h, length, depth, rng.uniform(5, 18), rng.integers(1 << 30)])
                s += length + rng.uniform(1, 6)
    return np.array(rows, dtype=np.float64).reshape(-1, 7)
