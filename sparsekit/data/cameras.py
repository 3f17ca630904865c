"""The six-camera rig: nuScenes-like mounting positions, yaw angles and fields of view.

Extrinsics are camera-from-ego (OpenCV camera axes: +x right, +y down, +z forward); the ego
frame is nuScenes' (+x forward, +y left, +z up, origin on the ground under the rear axle).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sparsekit.data.poses import invert, transform

CAMERA_NAMES: tuple[str, ...] = (
    "CAM_FRONT",
    "CAM_FRONT_LEFT",
    "CAM_FRONT_RIGHT",
    "CAM_BACK",
    "CAM_BACK_LEFT",
    "CAM_BACK_RIGHT",
)

# (x, y, z) mount in metres, yaw in degrees (0 = forward, + = left), horizontal FOV in degrees.
# Positions and yaws follow the nuScenes rig; the FOVs are those of its cropped, resized images.
_MOUNTS: dict[str, tuple[tuple[float, float, float], float, float]] = {
    "CAM_FRONT": ((1.70, 0.02, 1.51), 0.0, 70.0),
    "CAM_FRONT_LEFT": ((1.52, 0.49, 1.51), 55.0, 70.0),
    "CAM_FRONT_RIGHT": ((1.55, -0.49, 1.49), -55.0, 70.0),
    "CAM_BACK": ((0.03, 0.0, 1.57), 180.0, 110.0),
    "CAM_BACK_LEFT": ((1.04, 0.48, 1.56), 110.0, 70.0),
    "CAM_BACK_RIGHT": ((1.04, -0.48, 1.56), -110.0, 70.0),
}

# Rows above the principal point show sky; like nuScenes images cropped for detection, most
# of the image is road, so the horizon sits at this fraction of the height.
HORIZON_FRACTION = 0.35


@dataclass(frozen=True)
class CameraRig:
    """Calibration of V cameras for images of one size.

    Attributes:
        names: camera channel names, in view order.
        intrinsics: `[V, 3, 3]` pinhole matrices in pixels.
        cam_from_ego: `[V, 4, 4]` extrinsics.
        height: image height in pixels.
        width: image width in pixels.
    """

    names: tuple[str, ...]
    intrinsics: np.ndarray
    cam_from_ego: np.ndarray
    height: int
    width: int

    @property
    def ego_from_cam(self) -> np.ndarray:
        """`[V, 4, 4]` camera poses in the ego frame."""
        return invert(self.cam_from_ego)


def camera_rotation(yaw_deg: float) -> np.ndarray:
    """Rotation ego-from-camera of a level camera looking along `yaw_deg` (OpenCV axes)."""
    yaw = np.deg2rad(yaw_deg)
    forward = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    right = np.array([np.sin(yaw), -np.cos(yaw), 0.0])
    down = np.array([0.0, 0.0, -1.0])
    return np.stack([right, down, forward], axis=1)


def pinhole(
    width: int, height: int, hfov_deg: float, horizon: float = HORIZON_FRACTION
) -> np.ndarray:
    """Square-pixel intrinsics: horizontal FOV `hfov_deg`, the horizon at `horizon * height`."""
    f = (width / 2) / np.tan(np.deg2rad(hfov_deg) / 2)
    return np.array([[f, 0.0, width / 2], [0.0, f, horizon * height], [0.0, 0.0, 1.0]])


def nuscenes_rig(height: int, width: int) -> CameraRig:
    """The six nuScenes-like cameras for images of `height` x `width` pixels."""
    intrinsics, extrinsics = [], []
    for name in CAMERA_NAMES:
        position, yaw, fov = _MOUNTS[name]
        intrinsics.append(pinhole(width, height, fov))
        extrinsics.append(invert(transform(camera_rotation(yaw), np.array(position))))
    return CameraRig(CAMERA_NAMES, np.stack(intrinsics), np.stack(extrinsics), height, width)
