"""Rigid transforms, yaw angles and nuScenes quaternions ([w, x, y, z]) in numpy."""

from __future__ import annotations

import numpy as np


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
    half = np.asarray(yaw, dtype=np.float64) / 2
    zero = np.zeros_like(half)
    return np.stack([np.cos(half), zero, zero, np.sin(half)], axis=-1)


def quaternion_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices `[..., 3, 3]` of quaternions `[..., 4]` ([w, x, y, z], any norm)."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)


def matrix_quaternion(rotation: np.ndarray) -> np.ndarray:
    """The quaternion [w, x, y, z] (w >= 0) of one rotation matrix [3, 3]."""
    m = np.asarray(rotation, dtype=np.float64)
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    # Pick the numerically largest component first (Shepperd's method).
    cands = np.array([trace, m[0, 0], m[1, 1], m[2, 2]])
    i = int(np.argmax(cands))
    if i == 0:
        s = 2 * np.sqrt(1 + trace)
        c = [s / 4, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif i == 1:
        s = 2 * np.sqrt(1 + m[0, 0] - m[1, 1] - m[2, 2])
        c = [(m[2, 1] - m[1, 2]) / s, s / 4, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif i == 2:
        s = 2 * np.sqrt(1 + m[1, 1] - m[0, 0] - m[2, 2])
        c = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, s / 4, (m[1, 2] + m[2, 1]) / s]
    else:
        s = 2 * np.sqrt(1 + m[2, 2] - m[0, 0] - m[1, 1])
        c = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, s / 4]
    q = np.array(c)
    return q if q[0] >= 0 else -q
