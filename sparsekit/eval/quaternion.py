"""Quaternion rotations and yaws that agree bit for bit with the nuScenes devkit's.

The devkit turns a box's quaternion into its heading (`quaternion_yaw`) and its corners (`Box`,
for the bike-rack filter) through pyquaternion; these functions round each entry as
pyquaternion does. `sparsekit.data.poses.quaternion_matrix` goes through scipy, whose results
differ in the last bits, so evaluation uses these instead.
"""

from __future__ import annotations

import numpy as np

# Quaternions turned into matrices at once; bounds the (n, 4, 4) temporaries to a few MB.
_ROTATION_CHUNK = 65_536


def rotation_matrices(q: np.ndarray) -> np.ndarray:
    """The rotations `(N, 3, 3)` of quaternions `(N, 4)` [w, x, y, z], rounded as pyquaternion's
    `rotation_matrix`, which the devkit's `quaternion_yaw` and `Box` use.

    `q` is divided by its norm unless its squared norm is within 1e-14 of 1; the matrix is the
    lower-right block of the product of the quaternion's left-multiplication matrix with the
    transpose of its right-multiplication matrix. The squared norm and the product are taken
    by the same BLAS routines as pyquaternion's `np.dot` (stacked (1, 4) @ (4, 1) and 4x4
    products), so that each entry rounds the same.
    """
    q = np.asarray(q, dtype=np.float64).reshape(-1, 4)
    out = np.empty((len(q), 3, 3))
    for lo in range(0, len(q), _ROTATION_CHUNK):
        part = q[lo : lo + _ROTATION_CHUNK]
        with np.errstate(over="ignore", under="ignore"):
            square = _squared_norms(part)
            norm = np.sqrt(square)
            scale = ~(np.abs(1.0 - square) < 1e-14) & (norm > 0)
            part = np.where(scale[:, None], part / np.where(scale, norm, 1.0)[:, None], part)
            w, x, y, z = part.T
            left = np.stack(
                [[w, -x, -y, -z], [x, w, -z, y], [y, z, w, -x], [z, -y, x, w]]
            ).transpose(2, 0, 1)
            right = np.stack(
                [[w, -x, -y, -z], [x, w, z, -y], [y, -z, w, x], [z, y, -x, w]]
            ).transpose(2, 0, 1)
            out[lo : lo + len(part)] = np.matmul(left, right.transpose(0, 2, 1))[:, 1:, 1:]
    return out


def _squared_norms(q: np.ndarray) -> np.ndarray:
    """`q . q` `(N,)` of rows `(N, 4)`, one BLAS dot product each as pyquaternion's `np.dot`."""
    return np.matmul(q[:, None, :], q[:, :, None]).reshape(len(q))


def yaw_from_quaternion(q: np.ndarray) -> np.ndarray:
    """Heading about +z of quaternions `(N, 4)` [w, x, y, z], rounded as the devkit's
    `quaternion_yaw`: `arctan2` of the rotated x axis, the first column of `rotation_matrices`.

    A quaternion whose squared norm is no normal float (entries beyond about 1e154 or all
    below 1e-154) is first scaled by a power of two, which is exact; pyquaternion would divide
    it by an infinite norm, or leave it unscaled, and give the box heading 0 whatever it is.
    """
    q = np.asarray(q, dtype=np.float64)
    with np.errstate(over="ignore", under="ignore"):
        square = _squared_norms(q)
    extreme = ~(np.isfinite(square) & (square >= np.finfo(np.float64).tiny))
    if extreme.any():
        _, exponent = np.frexp(np.abs(q[extreme]).max(axis=1, keepdims=True))
        q = q.copy()
        q[extreme] = np.ldexp(q[extreme], -exponent)
    r = rotation_matrices(q)
    return np.arctan2(r[:, 1, 0], r[:, 0, 0])
