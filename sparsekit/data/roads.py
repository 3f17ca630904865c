"""Road layout of a synthetic scene: a route of straights and curves, and crossing streets.

Every road has one 3.5 m lane per direction (right-hand traffic), a bike lane, a parking
strip and a sidewalk on each side. Positions on a road are (s, d): arc length along its
centreline and lateral offset to the left of it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

LANE = 3.5  # travel lane width
BIKE = 1.5  # bike lane width
PARKING = 2.3  # parking strip width
ROAD_HALF = LANE + BIKE + PARKING  # kerb offset from the centreline
SIDEWALK = 3.5  # sidewalk width beyond the kerb

LANE_CENTRE = LANE / 2
BIKE_CENTRE = LANE + BIKE / 2
PARKING_CENTRE = LANE + BIKE + PARKING / 2


@dataclass
class Polyline:
    """A path sampled densely: points `[N, 2]`, cumulative arc length `[N]`, heading `[N]`."""

    points: np.ndarray
    s: np.ndarray = field(init=False)
    heading: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        seg = np.diff(self.points, axis=0)
        self.s = np.concatenate([[0.0], np.cumsum(np.hypot(seg[:, 0], seg[:, 1]))])
        h = np.arctan2(seg[:, 1], seg[:, 0])
        self.heading = np.unwrap(np.concatenate([h, h[-1:]]))

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def pose(self, s: np.ndarray, d: np.ndarray | float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Points `[..., 2]` and headings `[...]` at arc lengths `s`, offset `d` to the left.

        Beyond either end the path continues straight.
        """
        s = np.asarray(s, dtype=np.float64)
        heading = np.interp(s, self.s, self.heading)
        x = np.interp(s, self.s, self.points[:, 0])
        y = np.interp(s, self.s, self.points[:, 1])
        before, after = s < 0, s > self.s[-1]
        x = x + np.where(before, s, 0) * np.cos(self.heading[0])
        y = y + np.where(before, s, 0) * np.sin(self.heading[0])
        over = np.where(after, s - self.s[-1], 0)
        x = x + over * np.cos(self.heading[-1])
        y = y + over * np.sin(self.heading[-1])
        d = np.asarray(d, dtype=np.float64)
        x = x - d * np.sin(heading)
        y = y + d * np.cos(heading)
        return np.stack([x, y], axis=-1), heading

    def offset(self, d: float) -> np.ndarray:
        """The path's points shifted `d` to the left, `[N, 2]`."""
        return self.pose(self.s, d)[0]


@dataclass
class RoadLayout:
    """The route the ego drives and the streets crossing it.

    Attributes:
        route: the main road's centreline.
        crossings: centrelines of crossing streets (straight, perpendicular to the route).
        crossing_s: arc length along the route at which each crossing street meets it.
    """

    route: Polyline
    crossings: list[Polyline]
    crossing_s: list[float]

    def near_crossing(self, s: np.ndarray | float, margin: float) -> np.ndarray:
        """Whether route arc lengths lie within `margin` of a crossing street's kerb."""
        s = np.asarray(s, dtype=np.float64)
        out = np.zeros(s.shape, dtype=bool)
        for c in self.crossing_s:
            out |= np.abs(s - c) < ROAD_HALF + margin
        return out


def _route_points(
    rng: np.random.Generator, start: np.ndarray, heading: float, length: float
) -> tuple[np.ndarray, list[tuple[float, float]]]:
    """Route points every 0.5 m and the (start, end) arc lengths of its straight segments."""
    points = [start.copy()]
    straights: list[tuple[float, float]] = []
    pos, h, s = start.astype(np.float64), heading, 0.0
    step = 0.5
    while s < length:
        if rng.random() < 0.55 or not straights:
            seg_len = rng.uniform(50, 110)
            curvature = 0.0
            straights.append((s, s + seg_len))
        else:
            radius = rng.uniform(30, 90)
            turn = rng.uniform(0.35, 1.2) * rng.choice([-1.0, 1.0])
            seg_len = radius * abs(turn)
            curvature = np.sign(turn) / radius
        for _ in range(int(seg_len / step)):
            h += curvature * step
            pos = pos + step * np.array([np.cos(h), np.sin(h)])
            points.append(pos)
        s += int(seg_len / step) * step
    return np.stack(points), straights


def generate_layout(
    rng: np.random.Generator, start: np.ndarray, heading: float, length: float, ego_s: float
) -> RoadLayout:
    """A random route of `length` metres from `start`, with up to two crossing streets.

    Crossings sit on straight stretches ahead of the ego's start (`ego_s`), so they are seen.
    """
    points, straights = _route_points(rng, start, heading, length)
    route = Polyline(points)
    crossings: list[Polyline] = []
    crossing_s: list[float] = []
    for lo, hi in straights:
        lo, hi = max(lo + 25, ego_s - 30), hi - 25
        if hi <= lo or len(crossings) >= 2 or rng.random() < 0.35:
            continue
        s = rng.uniform(lo, hi)
        if any(abs(s - c) < 60 for c in crossing_s):
            continue
        centre, h = route.pose(np.array(s))
        # Crossing streets run from the route's right (-normal) to its left (+normal).
        normal = np.array([-np.sin(h), np.cos(h)])
        ts = np.arange(-90.0, 90.0 + 1e-6, 1.0)
        crossings.append(Polyline(centre[None, :] + ts[:, None] * normal[None, :]))
        crossing_s.append(float(s))
    return RoadLayout(route, crossings, crossing_s)
