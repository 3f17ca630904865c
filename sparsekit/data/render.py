"""Rasterising a simulated scene into six camera images with OpenCV.

Geometry (ego-frame corners to camera pixels) goes through kornia; faces are filled with
OpenCV in painter's order, far to near, with Lambertian shading from a per-scene sun and a
soft contact shadow under each object. An id buffer drawn in the same order counts each
agent's visible pixels: the `num_pts` proxy for nuScenes' lidar point count.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import kornia
import numpy as np
import torch

from sparsekit.data.appearance import FACADES, TEMPLATES, part_boxes, part_colours
from sparsekit.data.cameras import CameraRig
from sparsekit.data.ground import (
    HAZE_RGB,
    GroundMap,
    ground_views,
    haze_fraction,
    paint_ground,
    render_ground,
)
from sparsekit.data.world import World

NEAR = 0.1  # metres: faces are clipped at this camera depth
_SHIFT = 4  # sub-pixel bits for OpenCV polygon coordinates
# Corner c of a cuboid takes x from bit 0, y from bit 1, z from bit 2 of c.
_CORNER_BITS = np.array([[(c >> 0) & 1, (c >> 1) & 1, (c >> 2) & 1] for c in range(8)])
_FACES = np.array(
    [[0, 2, 6, 4], [1, 3, 7, 5], [0, 1, 5, 4], [2, 3, 7, 6], [0, 1, 3, 2], [4, 5, 7, 6]]
)
_NORMALS = np.array([[-1, 0, 0], [1, 0, 0], [0, -1, 0], [0, 1, 0], [0, 0, -1], [0, 0, 1]], float)


@dataclass
class FrameRender:
    """What the cameras saw at one keyframe.

    Attributes:
        images: `[V, H, W, 3]` uint8 RGB.
        visible_pixels: `[A]` pixels of each agent left visible after occlusion, all cameras.
        visibility: `[A]` visible fraction of each agent's silhouette in its best camera.
    """

    images: np.ndarray
    visible_pixels: np.ndarray
    visibility: np.ndarray


def _clip_near(poly: np.ndarray) -> np.ndarray:
    """The part of a convex polygon `[n, 3]` (camera frame) in front of z = NEAR."""
    out = []
    for i in range(len(poly)):
        a, b = poly[i], poly[(i + 1) % len(poly)]
        if a[2] >= NEAR:
            out.append(a)
        if (a[2] >= NEAR) != (b[2] >= NEAR):
            t = (NEAR - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.array(out).reshape(-1, 3)


def _project(points: np.ndarray, k_t: torch.Tensor) -> np.ndarray:
    """Pixels `[n, 2]` of a few camera-frame points `[n, 3]` (z >= NEAR).

    The bulk of the geometry goes through kornia in one call per camera; the handful of
    near-clipped polygons are projected here, where a per-call tensor round trip would cost
    more than the arithmetic.
    """
    k = k_t.numpy()
    uvw = points @ k.T
    return uvw[:, :2] / uvw[:, 2:3]


def _fixed_point(poly: np.ndarray, width: int) -> np.ndarray:
    """Pixel coordinates `[..., 2]` as OpenCV's fixed-point int32 (far-off values clamped)."""
    lim = 4.0 * width
    return (np.minimum(np.maximum(poly, -lim), lim + width) * (1 << _SHIFT) + 0.5).astype(np.int32)


def _behind_buildings(eye: np.ndarray, targets: np.ndarray, buildings: np.ndarray) -> np.ndarray:
    """Whether the sight line from `eye` [2] to each target `[A, 2]` crosses a building.

    Buildings are `[S, 7]` rows `[x, y, yaw, l, w, h, style]` in the same frame.
    """
    if len(buildings) == 0 or len(targets) == 0:
        return np.zeros(len(targets), dtype=bool)
    c, s = np.cos(buildings[:, 2]), np.sin(buildings[:, 2])

    def local(p: np.ndarray) -> np.ndarray:  # [..., 2] -> [..., S, 2] in each building frame
        d = p[..., None, :] - buildings[:, :2]
        return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)

    a, b = local(eye)[None], local(targets)
    half = buildings[:, 3:5] / 2
    # Liang-Barsky: clip the segment a->b to the box [-half, half].
    t0, t1 = np.zeros(b.shape[:2]), np.ones(b.shape[:2])
    for k in range(2):
        d = b[..., k] - a[..., k]
        with np.errstate(divide="ignore", invalid="ignore"):
            lo = (-half[:, k] - a[..., k]) / d
            hi = (half[:, k] - a[..., k]) / d
        inside = np.abs(a[..., k]) <= half[:, k]
        parallel = np.abs(d) < 1e-12
        t0 = np.where(parallel, np.where(inside, t0, 2.0), np.maximum(t0, np.minimum(lo, hi)))
        t1 = np.where(parallel, np.where(inside, t1, -1.0), np.minimum(t1, np.maximum(lo, hi)))
    return np.asarray((t0 < t1).any(axis=1))


class SceneRenderer:
    """Renders the keyframes of one simulated World for a camera rig."""

    def __init__(self, world: World, rig: CameraRig, rng: np.random.Generator) -> None:
        self.world, self.rig = world, rig
        keyframe_xy = world.ego_xy[::10]
        self.ground: GroundMap = paint_ground(rng, world.layout, keyframe_xy)
        self.views = ground_views(rig, self.ground.res, len(self.ground.levels))
        azimuth = rng.uniform(-np.pi, np.pi)
        self.sun = np.array([np.cos(azimuth) * 0.55, np.sin(azimuth) * 0.55, 0.8])
        self.sun /= np.linalg.norm(self.sun)
        self.agent_xy = np.array([a.xy for a in world.agents]).reshape(-1, len(world.times), 2)
        self.agent_yaw = np.array([a.yaw for a in world.agents]).reshape(-1, len(world.times))
        self.agent_size = np.array([a.size for a in world.agents]).reshape(-1, 3)
        boxes, colours, owner = [], [], []
        for i, agent in enumerate(world.agents):
            parts = TEMPLATES[(agent.name, agent.kind == "riding")]
            boxes.append(part_boxes(parts, agent.size))
            colours.append(part_colours(agent.name, parts, agent.style))
            owner += [i] * len(parts)
        for b in world.buildings:
            boxes.append(np.array([[-b[3] / 2, b[3] / 2, -b[4] / 2, b[4] / 2, 0.0, b[5]]]))
            colours.append(np.array([FACADES[int(b[6]) % len(FACADES)]], dtype=np.float64))
            owner.append(-1)
        boxes_arr = np.concatenate(boxes) if boxes else np.zeros((0, 6))
        self.colours = np.concatenate(colours) if colours else np.zeros((0, 3))
        self.owner = np.array(owner, dtype=np.int64)
        # Corners [P, 8, 3] of each part in its object's frame.
        lo, hi = boxes_arr[:, 0::2], boxes_arr[:, 1::2]
        self.local = np.where(_CORNER_BITS[None] == 1, hi[:, None, :], lo[:, None, :])

    def _poses(self, step: int) -> tuple[np.ndarray, np.ndarray]:
        """Global (x, y) `[P, 2]` and yaw `[P]` of every part's object at a time step."""
        world = self.world
        xy = np.concatenate(
            [np.array([a.xy[step] for a in world.agents]).reshape(-1, 2), world.buildings[:, :2]]
        )
        yaw = np.concatenate([np.array([a.yaw[step] for a in world.agents]), world.buildings[:, 2]])
        idx = np.where(
            self.owner >= 0, self.owner, len(world.agents) + np.cumsum(self.owner < 0) - 1
        )
        return xy[idx], yaw[idx]

    def render(self, keyframe: int) -> FrameRender:
        """Images and agent visibility at a keyframe."""
        world, rig, step = self.world, self.rig, keyframe * 10
        n_agents = len(world.agents)
        ego_xy, ego_yaw = world.ego_xy[step], world.ego_yaw[step]
        xy, yaw = self._poses(step)
        rel = yaw - ego_yaw
        c, s = np.cos(rel), np.sin(rel)
        rot = np.stack(
            [
                np.stack([c, -s, 0 * c], -1),
                np.stack([s, c, 0 * c], -1),
                np.broadcast_to([0.0, 0.0, 1.0], (len(c), 3)),
            ],
            -2,
        )  # [P, 3, 3] ego<-obj
        ce, se = np.cos(ego_yaw), np.sin(ego_yaw)
        d = xy - ego_xy
        centre = np.stack(
            [ce * d[:, 0] + se * d[:, 1], -se * d[:, 0] + ce * d[:, 1], 0 * d[:, 0]], -1
        )
        corners = np.einsum("pij,pcj->pci", rot, self.local) + centre[:, None, :]  # [P, 8, 3] ego
        normals = np.einsum("pij,fj->pfi", rot, _NORMALS)  # [P, 6, 3] ego
        sun_ego = np.array(
            [ce * self.sun[0] + se * self.sun[1], -se * self.sun[0] + ce * self.sun[1], self.sun[2]]
        )
        shade = 0.5 + 0.55 * np.clip(normals @ sun_ego, 0, None)  # [P, 6]
        face_rgb = self.colours[:, None, :] * shade[..., None]
        agent_xy = self.agent_xy[:, step]
        agent_ego = (agent_xy - ego_xy) @ np.array([[ce, -se], [se, ce]])
        footprints = self._footprints(step, agent_ego, ego_yaw)
        buildings_ego = world.buildings.copy()
        if len(buildings_ego):
            bd = buildings_ego[:, :2] - ego_xy
            buildings_ego[:, :2] = bd @ np.array([[ce, -se], [se, ce]])
            buildings_ego[:, 2] -= ego_yaw
        images, visible = [], np.zeros(n_agents, dtype=np.int64)
        visibility = np.zeros(n_agents)
        corners_t = torch.from_numpy(corners.reshape(1, -1, 3))
        for v in range(len(rig.names)):
            cam = rig.cam_from_ego[v]
            cam_t = kornia.geometry.transform_points(torch.from_numpy(cam)[None], corners_t)[0]
            cam_pts = cam_t.numpy().reshape(-1, 8, 3)
            eye = rig.ego_from_cam[v][:3, 3]
            hidden = _behind_buildings(eye[:2], agent_ego, buildings_ego)
            prints = footprints @ cam[:3, :3].T + cam[:3, 3]
            image, ids, area = self._camera(
                v, cam_pts, corners, normals, face_rgb, eye, hidden, prints, ego_xy, ego_yaw
            )
            counts = np.bincount(ids.ravel(), minlength=n_agents + 1)[1:]
            visible += counts
            with np.errstate(divide="ignore", invalid="ignore"):
                frac = np.where(area > 0, np.minimum(counts / area, 1.0), 0.0)
            visibility = np.maximum(visibility, frac)
            images.append(image)
        return FrameRender(np.stack(images), visible, visibility)

    def _footprints(self, step: int, agent_ego: np.ndarray, ego_yaw: float) -> np.ndarray:
        """Ego-frame ground quads `[A, 4, 3]` of the agents' boxes, a little enlarged."""
        size = self.agent_size * 0.54
        yaw = self.agent_yaw[:, step] - ego_yaw
        signs = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]], dtype=np.float64)
        local = signs[None] * size[:, None, :2]  # [A, 4, 2]
        c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
        x = c * local[..., 0] - s * local[..., 1] + agent_ego[:, None, 0]
        y = s * local[..., 0] + c * local[..., 1] + agent_ego[:, None, 1]
        return np.stack([x, y, np.full_like(x, 0.02)], axis=-1)

    def _camera(
        self,
        v: int,
        cam_pts: np.ndarray,
        corners: np.ndarray,
        normals: np.ndarray,
        face_rgb: np.ndarray,
        eye: np.ndarray,
        hidden: np.ndarray,
        prints: np.ndarray,
        ego_xy: np.ndarray,
        ego_yaw: float,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One camera's image `[H, W, 3]`, id buffer `[H, W]` and agents' silhouette areas `[A]`.

        Args:
            v: camera index.
            cam_pts: `[P, 8, 3]` part corners in this camera's frame.
            corners: `[P, 8, 3]` the same in the ego frame.
            normals: `[P, 6, 3]` ego-frame face normals.
            face_rgb: `[P, 6, 3]` shaded face colours.
            eye: `[3]` the camera centre in the ego frame.
            hidden: `[A]` agents whose centre is behind a building from this camera.
            prints: `[A, 4, 3]` agents' ground footprints in this camera's frame.
            ego_xy: the ego's global position; ego_yaw: its heading.
        """
        rig, h, w = self.rig, self.rig.height, self.rig.width
        n_agents = len(self.world.agents)
        k_t = torch.from_numpy(rig.intrinsics[v])
        faces = cam_pts[:, _FACES]  # [P, 6, 4, 3]
        face_ego = corners[:, _FACES].mean(axis=2)  # [P, 6, 3]
        facing = np.einsum("pfi,pfi->pf", normals, face_ego - eye) < 0
        in_front = (faces[..., 2] >= NEAR).any(axis=-1)
        dist = np.linalg.norm(faces.mean(axis=2), axis=-1)
        keep = facing & in_front & (dist < 200)
        pi, fi = np.nonzero(keep)
        owner = self.owner[pi]
        layer = np.where(owner < 0, 1, np.where(hidden[np.maximum(owner, 0)], 0, 2))
        z = np.maximum(faces[pi, fi, :, 2], NEAR)
        uv = (
            kornia.geometry.camera.project_points(
                torch.from_numpy(np.concatenate([faces[pi, fi, :, :2], z[..., None]], -1)), k_t
            )
        ).numpy()
        # Drop faces wholly outside the image (by their unclipped projection's bounds).
        partial = (faces[pi, fi, :, 2] < NEAR).any(axis=-1)
        lo, hi = uv.min(axis=1), uv.max(axis=1)
        onscreen = partial | ((hi[:, 0] >= 0) & (hi[:, 1] >= 0) & (lo[:, 0] <= w) & (lo[:, 1] <= h))
        fixed = list(_fixed_point(uv, w))
        polys = list(uv.astype(np.float32))  # [4, 2] per face; replaced where it is clipped
        for j in np.flatnonzero(partial):
            clipped = _clip_near(faces[pi[j], fi[j]])
            projected = _project(clipped, k_t)
            fixed[j] = _fixed_point(projected, w)
            polys[j] = projected.astype(np.float32)
        haze = haze_fraction(dist[pi, fi])[:, None]
        rgb = face_rgb[pi, fi] * (1 - haze) + HAZE_RGB * haze
        edge = (rgb * 0.6).tolist()
        rgb = rgb.tolist()
        ground = render_ground(self.views[v], self.ground, ego_xy, ego_yaw)
        mask = np.zeros((h, w), dtype=np.uint8)
        self._shadows(mask, prints, k_t)
        shadow = cv2.blur(mask, (3, 3)).astype(np.float32)[..., None] / 255.0
        image = np.clip(ground * (1 - 0.45 * shadow), 0, 255).astype(np.uint8)
        ids = np.zeros((h, w), dtype=np.uint16)
        area = np.zeros(n_agents)
        hulls: dict[int, list[np.ndarray]] = {}
        bounds = np.array([[0, 0], [w, 0], [w, h], [0, h]], dtype=np.float32)
        owners = owner.tolist()
        visible = np.flatnonzero(onscreen)
        order = visible[np.lexsort((-dist[pi, fi][visible], layer[visible]))]
        for j in order.tolist():
            pts = fixed[j]
            cv2.fillConvexPoly(image, pts, rgb[j], cv2.LINE_AA, _SHIFT)
            cv2.polylines(image, [pts], True, edge[j], 1, cv2.LINE_AA, _SHIFT)
            o = owners[j]
            cv2.fillConvexPoly(ids, pts, o + 1, cv2.LINE_8, _SHIFT)
            if o >= 0:
                hulls.setdefault(o, []).append(polys[j])
        for o, parts in hulls.items():
            hull = cv2.convexHull(np.concatenate(parts))
            inter, _ = cv2.intersectConvexConvex(hull.reshape(-1, 2), bounds)
            area[o] = max(inter, 0.0)
        return image, ids, area

    def _shadows(self, shadow: np.ndarray, prints: np.ndarray, k_t: torch.Tensor) -> None:
        """Contact shadows: the agents' footprints `[A, 4, 3]` (camera frame) on the ground."""
        w = shadow.shape[1]
        near = (prints[..., 2] >= NEAR).all(axis=1) & (prints[..., 2].min(axis=1) < 120)
        uv = kornia.geometry.camera.project_points(torch.from_numpy(prints[near]), k_t).numpy()
        polys = list(uv)
        for quad in prints[~near]:
            if (quad[:, 2] >= NEAR).any() and quad[:, 2].min() < 120:
                clipped = _clip_near(quad)
                polys.append(_project(clipped, k_t))
        for poly in polys:
            cv2.fillConvexPoly(shadow, _fixed_point(poly, w), 255, cv2.LINE_8, _SHIFT)
