"""Ego-frame sparsekit boxes become global submission and ground-truth files."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sparsekit.eval.boxfile import load_box_file
from sparsekit.eval.detection import evaluate
from sparsekit.eval.export import gt_boxes, submission_boxes, write_gt, write_submission


def pose(yaw, x, y):
    m = np.eye(4)
    m[:3, :3] = Rotation.from_euler("z", yaw).as_matrix()
    m[:3, 3] = [x, y, 0.5]
    return m


BOXES = np.array(
    [
        [10.0, 2.0, 1.0, 4.5, 1.9, 1.6, 0.3, 3.0, 0.0],
        [-5.0, -1.0, 0.8, 0.7, 0.6, 1.8, -1.0, 0.0, 0.0],
    ]
)


def test_submission_boxes_are_global_with_size_wlh_and_rotated_velocity():
    b = submission_boxes("s", BOXES, [0, 5], [0.9, 0.4], pose(math.pi / 2, 100, 200))
    assert b[0]["translation"] == pytest.approx([98.0, 210.0, 1.5])
    assert b[0]["size"] == [1.9, 4.5, 1.6]
    assert b[0]["velocity"] == pytest.approx([0.0, 3.0])
    yaw = Rotation.from_quat(b[0]["rotation"], scalar_first=True).as_euler("zyx")[0]
    assert yaw == pytest.approx(math.pi / 2 + 0.3)
    assert [x["detection_name"] for x in b] == ["car", "pedestrian"]
    assert [x["attribute_name"] for x in b] == ["vehicle.moving", "pedestrian.standing"]
    assert b[1]["detection_score"] == 0.4


def test_written_files_evaluate_a_perfect_detector_to_ap_1(tmp_path):
    poses = {"a": pose(0.4, 10, -3), "b": pose(-2.0, 500, 80)}
    gts = {
        t: gt_boxes(t, BOXES, [0, 5], p, num_pts=[4, 9], relevant=[True, False])
        for t, p in poses.items()
    }
    preds = {t: submission_boxes(t, BOXES, [0, 5], [0.9, 0.8], p) for t, p in poses.items()}
    gt_path = write_gt(tmp_path / "gt.json", gts, poses)
    pred_path = write_submission(tmp_path / "pred.json", preds)
    m = evaluate(gt_path, pred_path)
    assert m["mean_dist_aps"]["car"] == pytest.approx(1)
    assert m["mean_dist_aps"]["pedestrian"] == pytest.approx(1)
    assert m["label_tp_errors"]["car"]["orient_err"] == pytest.approx(0, abs=1e-9)
    assert json.loads(pred_path.read_text())["meta"]["use_camera"] is True


def test_ego_poses_give_ego_frame_distances(tmp_path):
    poses = {"a": pose(1.1, 300, -40)}
    gt = load_box_file(
        write_gt(tmp_path / "gt.json", {"a": gt_boxes("a", BOXES, [0, 5], poses["a"])}, poses),
        predictions=False,
    )
    t, _ = gt.ego_poses["a"]
    off = gt.boxes.translation[:, :2] - t[:2]
    assert np.hypot(*off.T) == pytest.approx(np.hypot(BOXES[:, 0], BOXES[:, 1]))
    assert gt.boxes.relevant.tolist() == [-1, -1]


def test_a_sample_without_boxes_gives_an_empty_list():
    assert submission_boxes("s", np.zeros((0, 9)), [], [], np.eye(4)) == []
