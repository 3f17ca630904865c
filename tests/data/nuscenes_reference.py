"""Reference restatements the nuScenes tests check the reader against, written independently
of sparsekit."""

from __future__ import annotations

import math

import numpy as np


def rotation_of(q: list[float]) -> np.ndarray:
    """The rotation matrix of a w-first quaternion (normalised), as pyquaternion's."""
    w, x, y, z = np.asarray(q, dtype=float) / math.sqrt(sum(float(v) ** 2 for v in q))
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )
