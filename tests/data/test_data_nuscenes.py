"""The nuScenes export and reader: a round trip, and bad input named by file and token."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from sparsekit.data.loader import MultiViewDataset
from sparsekit.data.nuscenes_format import TABLES
from sparsekit.data.nuscenes_reader import read_nuscenes
from sparsekit.data.poses import wrap_angle
from sparsekit.errors import UserError


def copy_of(exported: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "copy"
    shutil.copytree(exported, dst)
    return dst


def edit_table(root: Path, name: str, edit) -> None:
    path = root / "v1.0-mini" / f"{name}.json"
    rows = json.loads(path.read_text())
    edit(rows)
    path.write_text(json.dumps(rows))


def test_export_writes_every_table_and_the_images(exported, tiny_train):
    for name in TABLES:
        assert (exported / "v1.0-mini" / f"{name}.json").exists()
    images = list((exported / "samples" / "CAM_FRONT").glob("*.jpg"))
    assert len(images) == sum(len(s) for s in tiny_train)
    sd = json.loads((exported / "v1.0-mini" / "sample_data.json").read_text())[0]
    assert (sd["width"], sd["height"]) == (176, 64)


def test_round_trip_preserves_boxes_calibration_poses_and_timestamps(exported, tiny_train):
    back = read_nuscenes(exported, "v1.0-mini")
    assert [s.name for s in back] == [s.name for s in tiny_train]
    for a, b in zip(tiny_train, back, strict=True):
        assert a.sample_tokens == b.sample_tokens
        np.testing.assert_array_equal(a.timestamps, b.timestamps)
        np.testing.assert_allclose(a.ego_pose, b.ego_pose, atol=1e-9)
        np.testing.assert_allclose(a.intrinsics, b.intrinsics, atol=1e-9)
        np.testing.assert_allclose(a.extrinsics, b.extrinsics, atol=1e-9)
        for f in range(len(a)):
            assert len(a.boxes[f]) == len(b.boxes[f])
            assert len(set(b.instance_tokens[f])) == len(b.boxes[f])
            # Instances are renumbered by the reader; match through the box positions.
            for k in range(len(a.boxes[f])):
                j = int(np.argmin(np.abs(b.boxes[f][:, :2] - a.boxes[f][k, :2]).sum(axis=1)))
                got, want = b.boxes[f][j], a.boxes[f][k]
                # Velocities are the devkit's derived ones (the next tests), not the world's.
                np.testing.assert_allclose(got[:6], want[:6], atol=1e-4)
                assert abs(wrap_angle(got[6] - want[6])) < 1e-5
                assert b.labels[f][j] == a.labels[f][k]
                assert b.attributes[f][j] == a.attributes[f][k]
                assert b.num_pts[f][j] == a.num_pts[f][k]
                assert b.visibility[f][j] == a.visibility[f][k]


def test_reader_derives_futures_from_the_annotation_chain(exported, tiny_train):
    back = read_nuscenes(exported, "v1.0-mini")
    a, b = tiny_train[0], back[0]
    np.testing.assert_allclose(b.ego_future[0, :4], a.ego_future[0, :4], atol=1e-4)
    # The exported scene ends after 4 frames: the steps after it are the export's ego_future.
    np.testing.assert_array_equal(b.ego_future[0, 4:], a.ego_future[0, 4:])


def test_futures_at_tau_0_sit_on_their_boxes_under_a_tilted_ego(exported, tmp_path):
    # nuScenes ego poses carry pitch and roll and a height: futures take the same 3D transform
    # as the box rows (before, a 2D one put them sin(pitch) x z off their boxes).
    from scipy.spatial.transform import Rotation

    root = copy_of(exported, tmp_path)
    path = root / "v1.0-mini" / "ego_pose.json"
    poses = json.loads(path.read_text())
    for i, pose in enumerate(poses):
        w, x, y, z = pose["rotation"]
        tilt = Rotation.from_euler("xy", [2.0 + 0.1 * i, -3.0], degrees=True)
        q = (Rotation.from_quat([x, y, z, w]) * tilt).as_quat()
        pose["rotation"] = [q[3], q[0], q[1], q[2]]
        pose["translation"][2] = 40.0
    path.write_text(json.dumps(poses))
    for scene in read_nuscenes(root, "v1.0-mini"):
        for f, boxes in enumerate(scene.boxes):
            now = scene.future[f][:, 0]
            np.testing.assert_allclose(now[:, :2], boxes[:, :2], atol=1e-4)
            np.testing.assert_allclose(wrap_angle(now[:, 2] - boxes[:, 6]), 0.0, atol=1e-5)
            np.testing.assert_allclose(scene.ego_future[f, 0], 0.0, atol=1e-5)


def test_reader_output_loads_as_batches(exported):
    sample = MultiViewDataset(read_nuscenes(exported, "v1.0-mini"), (64, 176))[0]
    assert sample["images"].shape == (6, 3, 64, 176)


def test_missing_table_names_the_file(exported, tmp_path):
    root = copy_of(exported, tmp_path)
    (root / "v1.0-mini" / "instance.json").unlink()
    with pytest.raises(UserError, match="missing nuScenes table") as err:
        read_nuscenes(root, "v1.0-mini")
    assert err.value.file.endswith("instance.json")


def test_missing_image_names_the_file_and_sample(exported, tmp_path):
    root = copy_of(exported, tmp_path)
    victim = sorted((root / "samples" / "CAM_BACK").glob("*.jpg"))[0]
    victim.unlink()
    with pytest.raises(UserError, match="missing image") as err:
        read_nuscenes(root, "v1.0-mini")
    assert err.value.file == str(victim) and err.value.key.startswith("sample ")


def test_corrupt_image_names_the_file_and_sample_when_loaded(exported, tmp_path):
    root = copy_of(exported, tmp_path)
    scenes = read_nuscenes(root, "v1.0-mini")
    victim = Path(scenes[0].image_paths[0][2])
    victim.write_bytes(b"not a jpeg")
    with pytest.raises(UserError, match="unreadable image") as err:
        MultiViewDataset(scenes, (64, 176))[0]
    assert err.value.file == str(victim) and scenes[0].sample_tokens[0] in err.value.key


def test_truncated_jpeg_is_refused_where_padding_after_its_end_is_read(exported, tmp_path):
    # Cut at half, libjpeg decodes the rest as grey with only a warning; cut at its last two
    # bytes (the end-of-image marker) it decodes whole. Both are refused; zeros after the
    # marker (padding some writers add) are not a cut.
    root = copy_of(exported, tmp_path)
    scenes = read_nuscenes(root, "v1.0-mini")
    victim = Path(scenes[0].image_paths[0][1])
    data = victim.read_bytes()
    assert data.endswith(b"\xff\xd9")
    whole = MultiViewDataset(scenes, (64, 176))[0]["images"]
    victim.write_bytes(data + bytes(16))
    assert torch.equal(MultiViewDataset(scenes, (64, 176))[0]["images"], whole)
    for cut in (data[: len(data) // 2], data[:-2]):
        victim.write_bytes(cut)
        with pytest.raises(UserError, match="truncated JPEG") as err:
            MultiViewDataset(scenes, (64, 176))[0]
        assert err.value.file == str(victim) and scenes[0].sample_tokens[0] in err.value.key
    victim.write_bytes(b"")
    with pytest.raises(UserError, match="unreadable image"):
        MultiViewDataset(scenes, (64, 176))[0]


@pytest.mark.parametrize(
    "size",
    [
        [1.0, float("nan"), 1.0],
        [1.0, 0.0, 1.0],
        [-2.0, 4.0, 1.5],
        [1.0, 1e-300, 1.0],
        [1e-39, 1, 1],
    ],
)
def test_bad_box_size_names_the_annotation(exported, tmp_path, size):
    root = copy_of(exported, tmp_path)
    token = {}

    def spoil(rows):
        rows[3]["size"] = size
        token["t"] = rows[3]["token"]

    edit_table(root, "sample_annotation", spoil)
    with pytest.raises(UserError) as err:
        read_nuscenes(root, "v1.0-mini")
    assert err.value.file.endswith("sample_annotation.json") and token["t"] in err.value.key
    if all(v == v for v in size):  # the nan is caught earlier, as not a number
        assert err.value.message.startswith(f"size {size} has an entry below 1.18e-38 m")


def test_small_but_representable_box_size_is_read(exported, tmp_path):
    # A centimetre-thin box, and one at float32's smallest normal size: both stay positive.
    root = copy_of(exported, tmp_path)
    tiny = float(np.finfo(np.float32).tiny)

    def thin(rows):
        rows[3]["size"] = [0.01, rows[3]["size"][1], tiny]

    edit_table(root, "sample_annotation", thin)
    scenes = read_nuscenes(root, "v1.0-mini")
    sizes = np.concatenate([b[:, 3:6] for s in scenes for b in s.boxes])
    assert np.float32(tiny) in sizes and np.float32(0.01) in sizes


def test_unknown_category_is_named(exported, tmp_path):
    root = copy_of(exported, tmp_path)

    def rename(rows):
        for r in rows:
            if r["name"] == "vehicle.car":
                r["name"] = "vehicle.hovercraft"

    edit_table(root, "category", rename)
    with pytest.raises(UserError, match="unknown category 'vehicle.hovercraft'") as err:
        read_nuscenes(root, "v1.0-mini")
    assert err.value.file.endswith("category.json")


def test_non_detection_categories_are_skipped_not_errors(exported, tmp_path):
    root = copy_of(exported, tmp_path)

    def rename(rows):
        for r in rows:
            if r["name"] == "vehicle.car":
                r["name"] = "animal"

    edit_table(root, "category", rename)
    scenes = read_nuscenes(root, "v1.0-mini")
    assert all((s.labels[0] != 0).all() for s in scenes)


def test_camera_extrinsics_compensate_ego_motion_between_exposures(exported, tmp_path):
    root = copy_of(exported, tmp_path)
    before = read_nuscenes(exported, "v1.0-mini")[0]
    sd = json.loads((root / "v1.0-mini" / "sample_data.json").read_text())
    cs = {
        r["token"]: r
        for r in json.loads((root / "v1.0-mini" / "calibrated_sensor.json").read_text())
    }
    sensor = {
        r["token"]: r["channel"]
        for r in json.loads((root / "v1.0-mini" / "sensor.json").read_text())
    }
    target = next(
        r
        for r in sd
        if r["sample_token"] == before.sample_tokens[0]
        and sensor[cs[r["calibrated_sensor_token"]]["sensor_token"]] == "CAM_BACK"
    )

    def shift(rows):
        for r in rows:
            if r["token"] == target["ego_pose_token"]:
                r["translation"][0] += 1.0  # the ego had moved 1 m (global x) at this exposure

    edit_table(root, "ego_pose", shift)
    after = read_nuscenes(root, "v1.0-mini")[0]
    v = after.camera_names.index("CAM_BACK")
    global_from_ego = after.ego_pose[0]
    point_ego = np.array([-10.0, 0.5, 1.0, 1.0])
    point_global = global_from_ego @ point_ego
    # Seen from the moved camera, the same global point is 1 m further back along global x.
    moved = point_global - np.array([1.0, 0, 0, 0])
    expect = before.extrinsics[0, v] @ np.linalg.inv(global_from_ego) @ moved
    np.testing.assert_allclose(after.extrinsics[0, v] @ point_ego, expect, atol=1e-9)


def test_velocity_is_derived_like_the_devkit_whatever_the_export_stored(exported, tmp_path):
    """The devkit scores against `box_velocity`, not the export's `velocity` field: before,
    the reader read the field (the world's instantaneous velocity), so `sparsekit eval` on an
    export and the devkit on it disagreed in mAVE."""
    root = copy_of(exported, tmp_path)

    def spoil(rows):
        for r in rows:
            r["velocity"] = [40.0, -40.0, 0.0]

    edit_table(root, "sample_annotation", spoil)
    scene = read_nuscenes(root, "v1.0-mini")[0]

    def global_xy(f):
        pts = np.c_[scene.boxes[f][:, :3], np.ones(len(scene.boxes[f]))] @ scene.ego_pose[f].T
        return dict(zip(scene.instance[f].tolist(), pts[:, :2], strict=True))

    f = 1
    before, after = global_xy(f - 1), global_xy(f + 1)
    rot = scene.ego_pose[f][:2, :2]
    for k, inst in enumerate(scene.instance[f].tolist()):
        if inst in before and inst in after:
            # Centre difference of the neighbouring annotations, 1 s apart, in ego axes.
            expect = rot.T @ ((after[inst] - before[inst]) / 1.0)
            np.testing.assert_allclose(scene.boxes[f][k, 7:9], expect, atol=1e-3)


def test_corrupt_table_names_the_file(exported, tmp_path):
    root = copy_of(exported, tmp_path)
    (root / "v1.0-mini" / "sample.json").write_text("[{not json")
    with pytest.raises(UserError, match="unreadable JSON") as err:
        read_nuscenes(root, "v1.0-mini")
    assert err.value.file.endswith("sample.json") and err.value.key == "sample"


def test_large_images_are_resized_to_the_width_and_cropped_from_the_top(exported, tmp_path):
    """Like nuScenes' 1600x900 frames: shrink to the detector's width, keep the bottom rows."""
    root = copy_of(exported, tmp_path)
    pad = 40  # extra sky rows on top of each doubled image

    def enlarge(rows):
        for r in rows:
            if not r["camera_intrinsic"]:
                continue  # LIDAR_TOP: not a camera
            k = np.array(r["camera_intrinsic"])
            # A 2x upscale maps pixel centres u -> 2u + 0.5.
            k[:2] *= 2
            k[:2, 2] += 0.5
            k[1, 2] += pad
            r["camera_intrinsic"] = k.tolist()

    edit_table(root, "calibrated_sensor", enlarge)

    def declare(rows):  # the cameras' sample_data declare the new size, as the reader checks
        for r in rows:
            if r["width"]:
                r.update(width=2 * r["width"], height=2 * r["height"] + pad)

    edit_table(root, "sample_data", declare)
    for path in (root / "samples").rglob("*.jpg"):
        big = cv2.resize(cv2.imread(str(path)), None, fx=2, fy=2, interpolation=cv2.INTER_LINEAR)
        cv2.imwrite(
            str(path), np.concatenate([np.full((pad, big.shape[1], 3), 200, np.uint8), big])
        )
    small = MultiViewDataset(read_nuscenes(exported, "v1.0-mini"), (64, 176))[0]
    large = MultiViewDataset(read_nuscenes(root, "v1.0-mini"), (64, 176))[0]
    k0, k1 = small["intrinsics"], large["intrinsics"]
    np.testing.assert_allclose(k1, k0, rtol=1e-5, atol=1e-3)
    assert (large["images"] - small["images"]).abs().mean() < 0.05


@pytest.mark.parametrize("view", [3, 0])
def test_a_camera_image_of_another_size_names_the_file_and_sample_when_loaded(
    exported, tmp_path, view
):
    # The first camera's image is the odd one too: the size the other five share is the
    # sample's, so the message names that image, not the second.
    root = copy_of(exported, tmp_path)
    scenes = read_nuscenes(root, "v1.0-mini")
    victim = Path(scenes[0].image_paths[0][view])
    h, w = cv2.imread(str(victim)).shape[:2]
    cv2.imwrite(str(victim), np.zeros((2 * h, 2 * w, 3), np.uint8))
    with pytest.raises(UserError) as err:
        MultiViewDataset(scenes, (64, 176))[0]
    assert err.value.file == str(victim) and scenes[0].sample_tokens[0] in err.value.key
    views = len(scenes[0].image_paths[0])
    assert err.value.message == (
        f"is {2 * w}x{2 * h} pixels where {views - 1} of the sample's {views} camera images are "
        f"{w}x{h}; every camera image of a sample must have one size"
    )
