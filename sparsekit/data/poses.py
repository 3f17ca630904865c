"""Rigid transforms, yaw angles and nuScenes quaternions ([w, x, y, z]) in numpy."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def wrap_angle(angle: np.ndarray | float) -> np.ndarray:
    """Angles wrapped to [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


def transform(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """The 4x4 homogeneous matrix of a rotation [3, 3] and a translation [3]."""
    out = np.eye(4)
    out[:3, :3] = rotation
    out[:3, 3] = translation
    return out


def invert(matrix: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms `[..., 4, 4]`."""
    rot = np.swapaxes(matrix[..., :3, :3], -1, -2)
    out = np.zeros_like(matrix)
    out[..., :3, :3] = rot
    out[..., :3, 3] = -(rot @ matrix[..., :3, 3:4])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def yaw_matrix(yaw: float) -> np.ndarray:
    """Rotation [3, 3] about +z."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def planar_pose(x: float, y: float, yaw: float, z: float = 0.0) -> np.ndarray:
    """The 4x4 pose of a frame at (x, y, z) turned by `yaw` about +z."""
    return transform(yaw_matrix(yaw), np.array([x, y, z]))


def matrix_yaw(matrix: np.ndarray) -> np.ndarray:
    """Yaw about +z of rotations `[..., 3, 3]` (or the rotation part of `[..., 4, 4]`)."""
    return np.arctan2(matrix[..., 1, 0], matrix[..., 0, 0])


def yaw_quaternion(yaw: np.ndarray | float) -> np.ndarray:
    """Quaternions `[..., 4]` ([w, x, y, z]) of rotations about +z."""
    yaw = np.asarray(yaw, dtype=np.float64)
    quat = Rotation.from_euler("z", yaw.reshape(-1)).as_quat(scalar_first=True)
    return quat.reshape(*yaw.shape, 4)


def quaternion_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices `[..., 3, 3]` of quaternions `[..., 4]` ([w, x, y, z], any norm)."""
    q = np.asarray(q, dtype=np.float64)
    matrices = Rotation.from_quat(q.reshape(-1, 4), scalar_first=True).as_matrix()
    return matrices.reshape(*q.shape[:-1], 3, 3)


def matrix_quaternion(rotation: np.ndarray) -> np.ndarray:
    """The quaternion [w, x, y, z] (w >= 0) of one rotation matrix [3, 3]."""
    q = Rotation.from_matrix(np.asarray(rotation, dtype=np.float64)).as_quat(scalar_first=True)
    return q if q[0] >= 0 else -q
