"""Cycles on the face of a bike rack: kept or dropped exactly as the devkit's float64 test says.

Devkit rule pinned here (`eval/common/loaders.py` filter_eval_boxes, which calls
`utils/geometry_utils.py` points_in_box on a `Box` of the rack): the rack's eight corners are
built first (`Box.corners`: [+-l/2, +-w/2, +-h/2] rotated, then the centre added), and a cycle
centre is inside when its offset from the first corner (front-left-top), projected on each of
the three edges leaving that corner, lies in [0, edge . edge], boundary included. On a face the
outcome is decided by how that corner rounds, not by the offset from the centre: with the
identity rotation the front face sits at the float64 sum `x + l / 2`.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from eval_builders import box, files

from sparsekit.classes import DETECTION_CLASSES
from sparsekit.eval.boxfile import BoxTable
from sparsekit.eval.detection import evaluate
from sparsekit.eval.filters import SkippedBoxesWarning, _box_corners, _in_bike_rack


def rack_case(rack_x: float, rack_length: float, cycle_x: float) -> dict:
    rack = {
        "translation": [rack_x, 0.0, 0.5],
        "size": [1.0, rack_length, 1.0],  # [w, l, h]: the length runs along x (no rotation)
        "rotation": [1.0, 0.0, 0.0, 0.0],
    }
    cycle = box("s0", cycle_x, 0.0, "bicycle") | {"translation": [cycle_x, 0.0, 0.5]}
    gt, pred = files([cycle], [cycle | {"detection_score": 0.9}])
    gt["bike_racks"] = {"s0": [rack]}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SkippedBoxesWarning)
        return evaluate(gt, pred)


@pytest.mark.parametrize(
    ("rack_x", "rack_length", "cycle_x", "kept"),
    [
        # 1.0 + 0.6 rounds to the double 1.6: the cycle's offset from the front corner is
        # exactly 0, inside (the offset from the centre, 1.6 - 1.0, would be 0.6000000000000001,
        # more than half the length).
        (1.0, 1.2, 1.6, False),
        # 0.2 + 0.7 rounds to 0.8999999999999999, one ulp short of 0.9: the cycle lies beyond
        # the front corner, outside (from the centre, 0.9 - 0.2 would be exactly 0.7).
        (0.2, 1.4, 0.9, True),
        # Back faces, measured from the same front corner. Rack at 0.9, 1.4 long: front corner
        # 0.9 + 0.7 = 1.6, back corner 0.9 - 0.7 = 0.20000000000000007, edge -1.4; a cycle at 0.2
        # is -1.4000000000000001 from the front corner, projection 1.96 > edge . edge
        # 1.9599999999999997: outside (from the centre it would be exactly 0.7, inside).
        (0.9, 1.4, 0.2, True),
        # Rack at 1.0, 1.2 long: the edge and the cycle at 0.4 are both -1.2000000000000002 from
        # the front corner: projection == edge . edge, inside.
        (1.0, 1.2, 0.4, False),
    ],
)
def test_a_cycle_on_a_rack_face_is_dropped_as_the_devkits_corner_test_says(
    rack_x, rack_length, cycle_x, kept
):
    m = rack_case(rack_x, rack_length, cycle_x)
    assert (m["num_gt"], m["num_pred"]) == ((1, 1) if kept else (0, 0))
    assert m["mean_dist_aps"]["bicycle"] == pytest.approx(1.0 if kept else 0.0, abs=1e-12)


def test_turned_racks_decide_face_points_one_point_at_a_time_as_the_devkit():
    """The vectorised test equals the devkit's rule applied to one cycle at a time with plain
    `np.dot` (corners of each rack, offset from the first corner, three projections), for
    cycles placed on the corners, edges and faces of turned and tilted racks."""
    rng = np.random.default_rng(0)
    racks, cycles = [], []
    for k in range(30):
        yaw = (math.pi / 2, math.pi, -math.pi / 2, 0.3 * k)[k % 4]
        q = [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]
        if k % 5 == 4:
            q = np.round(rng.normal(0, 1, 4), 2).tolist()  # tilted, not normalised
        rack = np.array(
            [*np.round(rng.uniform(-9, 9, 3), 1), *np.round(rng.uniform(1, 4, 3), 1), *q]
        )
        corners = _box_corners(rack[:3], rack[3:6], rack[6:])
        racks.append(rack)
        cycles += [corners[:, rng.integers(8)] for _ in range(3)]
        cycles += [
            np.round((corners[:, 0] + corners[:, rng.integers(1, 8)]) / 2, 2) for _ in range(3)
        ]
    centres = np.array(cycles)
    table = _cycle_table(centres)
    got = _in_bike_rack(table, {"s0": np.array(racks)})

    def one_point(rack: np.ndarray, p: np.ndarray) -> bool:
        c = _box_corners(rack[:3], rack[3:6], rack[6:])
        v = p.reshape(3, 1) - c[:, [0]]
        return all(
            0 <= np.dot(c[:, e] - c[:, 0], v)[0] <= np.dot(c[:, e] - c[:, 0], c[:, e] - c[:, 0])
            for e in (4, 1, 3)
        )

    expected = np.array([any(one_point(r, p) for r in racks) for p in centres])
    assert 0 < expected.sum() < len(expected)
    np.testing.assert_array_equal(got, expected)


def _cycle_table(centres: np.ndarray) -> BoxTable:
    n = len(centres)
    return BoxTable(
        tokens=("s0",),
        sample=np.zeros(n, dtype=np.int64),
        index=np.arange(n),
        translation=centres,
        size=np.ones((n, 3)),
        yaw=np.zeros(n),
        velocity=np.zeros((n, 2)),
        label=np.full(n, DETECTION_CLASSES.index("bicycle")),
        score=np.full(n, -1.0),
        attribute=np.full(n, -1),
        num_pts=np.full(n, -1),
        ego_translation=np.full((n, 3), np.nan),
        relevant=np.full(n, -1, dtype=np.int8),
    )
