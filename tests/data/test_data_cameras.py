"""The camera rig: nuScenes channel order and yaw angles, OpenCV axes, horizontal FOVs."""

from __future__ import annotations

import numpy as np

from sparsekit.data.cameras import CAMERA_NAMES, nuscenes_rig


def project(rig, v, point):
    cam = rig.cam_from_ego[v] @ np.append(point, 1.0)
    uvw = rig.intrinsics[v] @ cam[:3]
    return uvw[:2] / uvw[2], cam[2]


def test_rig_has_six_nuscenes_channels_in_order():
    assert CAMERA_NAMES == (
        "CAM_FRONT",
        "CAM_FRONT_LEFT",
        "CAM_FRONT_RIGHT",
        "CAM_BACK",
        "CAM_BACK_LEFT",
        "CAM_BACK_RIGHT",
    )


def test_point_ahead_projects_to_the_front_camera_centre_column():
    rig = nuscenes_rig(128, 352)
    (u, v), depth = project(rig, 0, np.array([21.7, 0.02, 1.51]))
    assert np.isclose(u, 176) and np.isclose(v, 0.35 * 128) and np.isclose(depth, 20.0)


def test_front_focal_length_gives_a_70_degree_fov():
    rig = nuscenes_rig(128, 352)
    assert np.isclose(rig.intrinsics[0, 0, 0], 176 / np.tan(np.deg2rad(35)))
    assert np.isclose(rig.intrinsics[3, 0, 0], 176 / np.tan(np.deg2rad(55)))


def test_left_camera_sees_points_on_the_left_and_extrinsics_are_rotations():
    rig = nuscenes_rig(128, 352)
    _, depth = project(rig, 1, np.array([5.0, 8.0, 1.0]))
    assert depth > 0
    _, depth_right = project(rig, 2, np.array([5.0, 8.0, 1.0]))
    assert depth_right < 0
    for m in rig.cam_from_ego:
        assert np.isclose(np.linalg.det(m[:3, :3]), 1.0)
