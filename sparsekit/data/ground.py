"""The ground seen by each camera: a painted top-down map of the scene, looked up per pixel.

The ground is flat (z = 0 in the ego frame) and the cameras are fixed to the ego, so every
pixel below the horizon always sees the same ego-frame ground point. Rendering the ground is
then one 2D rigid transform and a `cv2.remap` per camera, from a mip pyramid of the map so
far-away texture does not shimmer. Lane markings, crosswalks and sidewalk tiles give the
detector the perspective cues it needs for depth.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from sparsekit.data.cameras import CameraRig
from sparsekit.data.roads import BIKE, LANE, ROAD_HALF, SIDEWALK, Polyline, RoadLayout

FAR = 160.0  # metres beyond which the ground is lost in haze
MAP_MARGIN = 110.0  # the map covers this far around the ego; beyond, plain grass in haze
HAZE_RGB = np.array([196.0, 204.0, 212.0])
SKY_TOP_RGB = np.array([110.0, 150.0, 205.0])
_GRASS = (88, 116, 62)
_SIDEWALK = (172, 168, 160)
_ASPHALT = (78, 78, 82)
_WHITE = (232, 232, 228)
_YELLOW = (222, 186, 40)


@dataclass
class GroundMap:
    """A top-down RGB map: `levels[i]` is the map at resolution `res * 2**i` m/px.

    Pixel (row, col) of level 0 covers global x = x0 + col * res, y = y1 - row * res.
    """

    levels: list[np.ndarray]
    x0: float
    y1: float
    res: float


@dataclass
class GroundView:
    """Per-pixel ground geometry of one camera (fixed for the rig).

    Attributes:
        shape: (H, W) of the image.
        sky: `[H * W, 3]` background colour (sky, and haze at the horizon), float32.
        levels: per mip level, the flat indices `[n]` of the pixels sampling it, their
            ego-frame ground points `[n, 2]` and haze fractions `[n, 1]`.
    """

    shape: tuple[int, int]
    sky: np.ndarray
    levels: list[tuple[np.ndarray, np.ndarray, np.ndarray]]


def haze_fraction(distance: np.ndarray) -> np.ndarray:
    """How much of the haze colour covers something at `distance` metres."""
    return np.clip(distance / FAR, 0.0, 1.0) ** 1.6


def ground_views(rig: CameraRig, res: float, levels: int) -> list[GroundView]:
    """Ground geometry of each camera of the rig for a map of resolution `res` (memoised)."""
    key = (rig.height, rig.width, rig.intrinsics.tobytes(), rig.cam_from_ego.tobytes(), res, levels)
    if key not in _VIEWS:
        _VIEWS.clear()  # one rig at a time is the rule; keep memory bounded
        _VIEWS[key] = _ground_views(rig, res, levels)
    return _VIEWS[key]


_VIEWS: dict[tuple, list[GroundView]] = {}


def _ground_views(rig: CameraRig, res: float, levels: int) -> list[GroundView]:
    h, w = rig.height, rig.width
    # Pixel centres sit at integer coordinates (OpenCV's convention, as in the intrinsics).
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    pix = np.stack([u, v, np.ones_like(u)], axis=-1)
    out = []
    for k_mat, pose in zip(rig.intrinsics, rig.ego_from_cam, strict=True):
        rays = pix @ np.linalg.inv(k_mat).T @ pose[:3, :3].T
        origin = pose[:3, 3]
        down = rays[..., 2] < -1e-6
        t = np.where(down, -origin[2] / np.where(down, rays[..., 2], -1.0), 0.0)
        xy = origin[:2] + t[..., None] * rays[..., :2]
        dist = np.hypot(xy[..., 0] - origin[0], xy[..., 1] - origin[1])
        seen = down & (dist < FAR)
        # Texel footprint: lateral spread grows with distance, the longitudinal with its square.
        f = k_mat[0, 0]
        footprint = np.sqrt((dist / f) * (dist * dist / (origin[2] * f)))
        level = np.clip(np.floor(np.log2(np.maximum(footprint, 1e-6) / res)), 0, levels - 1)
        level = np.where(seen, level, -1).ravel()
        haze = haze_fraction(dist).ravel()
        up = np.clip(-rays[..., 2] / np.linalg.norm(rays, axis=-1), -1, 0)
        sky = HAZE_RGB + (SKY_TOP_RGB - HAZE_RGB) * np.sqrt(-up)[..., None] * 1.6
        sky = np.clip(sky, 0, 255).reshape(-1, 3).astype(np.float32)
        xy = xy.reshape(-1, 2)
        per_level = []
        for i in range(levels):
            idx = np.flatnonzero(level == i)
            per_level.append((idx, xy[idx].astype(np.float64), haze[idx, None].astype(np.float32)))
        out.append(GroundView((h, w), sky, per_level))
    return out


class _Painter:
    """Draws polylines given in global metres onto the map image."""

    def __init__(self, img: np.ndarray, x0: float, y1: float, res: float) -> None:
        self.img, self.x0, self.y1, self.res = img, x0, y1, res

    def px(self, xy: np.ndarray) -> np.ndarray:
        cols = (xy[:, 0] - self.x0) / self.res
        rows = (self.y1 - xy[:, 1]) / self.res
        return np.round(np.stack([cols, rows], axis=-1) * 4).astype(np.int32)

    def line(self, xy: np.ndarray, colour: tuple[int, int, int], width: float) -> None:
        if len(xy) >= 2:
            thick = max(1, int(round(width / self.res)))
            cv2.polylines(self.img, [self.px(xy)], False, colour, thick, cv2.LINE_8, shift=2)

    def dashed(self, path: Polyline, d: float, keep: np.ndarray, colour, width, dash, gap) -> None:
        pts = path.offset(d)
        on = ((path.s % (dash + gap)) < dash) & keep
        edges = np.flatnonzero(np.diff(np.concatenate([[0], on.astype(np.int8), [0]])))
        for a, b in zip(edges[::2], edges[1::2], strict=True):
            self.line(pts[a:b], colour, width)


def _paint_street(p: _Painter, path: Polyline, keep: np.ndarray, tiles: np.ndarray) -> None:
    """Markings of one street: centre line, lane edges, bike lanes, kerbs, sidewalk tiles."""
    for sign in (-1, 1):
        p.dashed(path, sign * 0.15, keep, _YELLOW, 0.12, 1e9, 1.0)
        p.dashed(path, sign * LANE, keep, _WHITE, 0.15, 1e9, 1.0)
        p.dashed(path, sign * (LANE + BIKE), keep, _WHITE, 0.1, 2.0, 4.0)
        p.dashed(path, sign * ROAD_HALF, keep, (205, 205, 200), 0.25, 1e9, 1.0)
        inner, outer = (
            path.offset(sign * (ROAD_HALF + 0.2)),
            path.offset(sign * (ROAD_HALF + SIDEWALK)),
        )
        for i in np.flatnonzero(tiles):
            p.line(np.stack([inner[i], outer[i]]), (140, 138, 132), 0.06)


def _crosswalk(p: _Painter, path: Polyline, s: float) -> None:
    centre, heading = path.pose(np.array(s))
    along = np.array([np.cos(heading), np.sin(heading)])
    normal = np.array([-np.sin(heading), np.cos(heading)])
    for d in np.arange(-ROAD_HALF + 0.5, ROAD_HALF, 1.0):
        a = centre + d * normal
        p.line(np.stack([a - 1.5 * along, a + 1.5 * along]), _WHITE, 0.5)


def _texture(rng: np.random.Generator, shape: tuple[int, int], res: float) -> np.ndarray:
    """Grass-coloured ground with patches (about 2 m) and fine grain, uint8 `[H, W, 3]`."""
    cell = max(2, int(2.0 / res))
    patches = rng.normal(0, 14, size=(max(2, shape[0] // cell), max(2, shape[1] // cell)))
    field = cv2.resize(
        patches.astype(np.float32), (shape[1], shape[0]), interpolation=cv2.INTER_LINEAR
    )
    tile = rng.normal(0, 6, size=(256, 256)).astype(np.float32)
    grain = cv2.repeat(tile, shape[0] // 256 + 1, shape[1] // 256 + 1)[: shape[0], : shape[1]]
    field = cv2.add(field, grain)
    return cv2.merge([cv2.convertScaleAbs(field, alpha=1.0, beta=g) for g in _GRASS])


def paint_ground(
    rng: np.random.Generator,
    layout: RoadLayout,
    centre_xy: np.ndarray,
    levels: int = 4,
    res: float = 0.1,
) -> GroundMap:
    """The ground map around the ego's positions `centre_xy` `[T, 2]`, out to MAP_MARGIN."""
    lo = centre_xy.min(axis=0) - MAP_MARGIN
    hi = centre_xy.max(axis=0) + MAP_MARGIN
    res = max(res, float((hi - lo).max()) / 3072)
    shape = (int((hi[1] - lo[1]) / res) + 1, int((hi[0] - lo[0]) / res) + 1)
    img = _texture(rng, shape, res)
    p = _Painter(img, float(lo[0]), float(hi[1]), res)
    streets = [layout.route, *layout.crossings]
    for street in streets:
        p.line(street.points, _SIDEWALK, 2 * (ROAD_HALF + SIDEWALK))
    for street in streets:
        p.line(street.points, _ASPHALT, 2 * ROAD_HALF)
    route = layout.route
    tiles = (route.s % 1.5) < 0.5
    _paint_street(
        p,
        route,
        ~layout.near_crossing(route.s, 0.0),
        tiles & ~layout.near_crossing(route.s, SIDEWALK),
    )
    for street in layout.crossings:
        away = np.abs(street.s - street.length / 2)
        _paint_street(
            p, street, away > ROAD_HALF, ((street.s % 1.5) < 0.5) & (away > ROAD_HALF + SIDEWALK)
        )
    for s in layout.crossing_s:
        for offset in (-(ROAD_HALF + 2.5), ROAD_HALF + 2.5):
            _crosswalk(p, route, s + offset)
    pyramid = [img]
    for _ in range(levels - 1):
        pyramid.append(cv2.pyrDown(pyramid[-1]))
    return GroundMap(pyramid, float(lo[0]), float(hi[1]), res)


def render_ground(
    view: GroundView, ground: GroundMap, ego_xy: np.ndarray, ego_yaw: float
) -> np.ndarray:
    """The camera's image of ground and sky, `[H, W, 3]` float32 RGB."""
    c, s = np.cos(ego_yaw), np.sin(ego_yaw)
    out = view.sky.copy()
    for (idx, xy, haze), level, i in zip(
        view.levels, ground.levels, range(len(ground.levels)), strict=True
    ):
        if len(idx) == 0:
            continue
        gx = c * xy[:, 0] - s * xy[:, 1] + ego_xy[0]
        gy = s * xy[:, 0] + c * xy[:, 1] + ego_xy[1]
        # Level i texel j spans level-0 texels [j 2^i, (j + 1) 2^i).
        scale = 1.0 / (1 << i)
        col = ((gx - ground.x0) * (scale / ground.res) - 0.5 * (1 - scale)).astype(np.float32)
        row = ((ground.y1 - gy) * (scale / ground.res) - 0.5 * (1 - scale)).astype(np.float32)
        sampled = cv2.remap(
            level,
            col[None],
            row[None],
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=_GRASS,
        )[0]
        out[idx] = sampled * (1 - haze) + out[idx] * haze
    return out.reshape(*view.shape, 3)
