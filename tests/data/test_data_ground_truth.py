"""Ground truth for the evaluation: per-sample arrays and the GT JSON file."""

from __future__ import annotations

import json

import numpy as np

from sparsekit.data.ground_truth import samples, with_devkit_velocities, write_ground_truth
from sparsekit.data.scene import SceneRecord
from sparsekit.data.world import EGO_SIZE


def test_samples_walk_every_frame_with_matching_arrays(tiny_train):
    truths = list(samples(tiny_train))
    assert len(truths) == sum(len(s) for s in tiny_train)
    t = truths[1]
    assert t.frame == 1 and t.sample_token == tiny_train[0].sample_tokens[1]
    assert t.future.shape == (len(t.boxes), 11, 3) and t.ego_future.shape == (11, 3)


def test_corridor_inputs_carry_sizes_and_the_ego_size(tiny_train):
    t = next(samples(tiny_train))
    ego, agents = t.corridor_inputs()
    assert ego.shape == (11, 5) and agents.shape == (len(t.boxes), 11, 5)
    np.testing.assert_allclose(ego[:, 2:4], np.broadcast_to(EGO_SIZE, (11, 2)))
    np.testing.assert_allclose(agents[:, 0, 2:4], t.boxes[:, 3:5])


def test_gt_file_has_every_sample_with_num_pts_relevance_and_ego_poses(tiny_train, tmp_path):
    path = write_ground_truth(tiny_train, tmp_path / "gt.json")
    gt = json.loads(path.read_text())
    assert set(gt["results"]) == {tok for s in tiny_train for tok in s.sample_tokens}
    assert set(gt["ego_poses"]) == set(gt["results"])
    scene = tiny_train[0]
    boxes = gt["results"][scene.sample_tokens[0]]
    assert len(boxes) == len(scene.boxes[0])
    assert [b["num_pts"] for b in boxes] == scene.num_pts[0].tolist()
    assert all(isinstance(b["relevant"], bool) for b in boxes)
    np.testing.assert_allclose(boxes[0]["size"], scene.boxes[0][0, [4, 3, 5]], rtol=1e-6)


def _hand_scene(world_velocity: bool = True) -> SceneRecord:
    """Five keyframes 0.5 s apart but for a 1 s gap before the fourth (times 0, 0.5, 1, 2,
    2.5 s after 1000 s); the ego stands at the origin facing +x, but at frame 2 faces +y.

    Instances (global x, y of the centre per annotated frame):
    - 1 at frames 0, 1, 2: (0, 0), (1, 0), (4, 0);
    - 2 at frame 1 only;
    - 3 at frames 0 and 4, 2.5 s apart: (0, 10), (5, 10);
    - 4 at frames 2, 3, 4: (0, 20), (3, 20), (3, 21).
    """
    times = 1000.0 + np.array([0.0, 0.5, 1.0, 2.0, 2.5])
    poses = np.repeat(np.eye(4)[None], 5, axis=0)
    poses[2, :2, :2] = [[0.0, -1.0], [1.0, 0.0]]  # yaw +90 degrees: ego x is global +y
    at = {
        0: {1: (0, 0), 3: (0, 10)},
        1: {1: (1, 0), 2: (7, 7)},
        2: {1: (4, 0), 4: (0, 20)},
        3: {4: (3, 20)},
        4: {3: (5, 10), 4: (3, 21)},
    }
    boxes, instance = [], []
    for f in range(5):
        rows = []
        for xy in at[f].values():
            local = np.linalg.inv(poses[f]) @ np.array([*xy, 0.8, 1.0])
            rows.append([*local[:3], 4.0, 2.0, 1.6, 0.0, 99.0, 99.0])  # 99: the world's
        boxes.append(np.array(rows, dtype=np.float32))
        instance.append(np.array(list(at[f]), dtype=np.int64))
    n = [len(b) for b in boxes]
    return SceneRecord(
        name="hand",
        token="hand",
        sample_tokens=[f"s{f}" for f in range(5)],
        timestamps=times,
        ego_pose=poses,
        intrinsics=np.zeros((5, 1, 3, 3)),
        extrinsics=np.zeros((5, 1, 4, 4)),
        camera_names=("CAM_FRONT",),
        image_paths=[["x.jpg"]] * 5,
        boxes=boxes,
        labels=[np.zeros(k, dtype=np.int64) for k in n],
        attributes=[["vehicle.moving"] * k for k in n],
        num_pts=[np.ones(k, dtype=np.int64) for k in n],
        visibility=[np.ones(k, dtype=np.int64) for k in n],
        instance=instance,
        future=[np.zeros((k, 11, 3), dtype=np.float32) for k in n],
        ego_future=np.zeros((5, 11, 3), dtype=np.float32),
        world_velocity=world_velocity,
    )


def test_synthetic_velocities_are_derived_as_the_devkit_derives_an_exports():
    """The devkit's `box_velocity`: (last - first) / (t_last - t_first) over the previous and
    next annotations of the instance (itself where one is missing), NaN for a lone annotation
    or a gap over 1.5 s (3 s when both neighbours exist); global, then in the ego's axes."""
    scene = with_devkit_velocities(_hand_scene())
    v = {
        (f, int(i)): scene.boxes[f][k, 7:9]
        for f in range(5)
        for k, i in enumerate(scene.instance[f])
    }
    nan = [np.nan, np.nan]
    expect = {
        (0, 1): [2.0, 0.0],  # (1 - 0) / 0.5
        (1, 1): [4.0, 0.0],  # centred: (4 - 0) / 1.0
        (2, 1): [0.0, -6.0],  # (4 - 1) / 0.5 = 6 along global x, which is -y for an ego facing +y
        (1, 2): nan,  # lone
        (0, 3): nan,  # its one neighbour 2.5 s away (> 1.5 s)
        (4, 3): nan,
        (2, 4): [0.0, -3.0],  # (3 - 0) / 1.0 global x; ego faces +y
        (3, 4): [2.0, 2.0 / 3.0],  # centred, 1.5 s: (3, 21) - (0, 20)
        (4, 4): [0.0, 2.0],  # (3, 21) - (3, 20) over 0.5 s
    }
    assert set(v) == set(expect)
    for key, value in expect.items():
        np.testing.assert_allclose(v[key], value, atol=1e-5, err_msg=str(key))
    assert not scene.world_velocity
    # Everything else stays; a scene whose velocities already are the devkit's is left alone.
    original = _hand_scene()
    for a, b in zip(scene.boxes, original.boxes, strict=True):
        np.testing.assert_array_equal(a[:, :7], b[:, :7])
    as_read = _hand_scene(world_velocity=False)
    assert with_devkit_velocities(as_read) is as_read


def test_a_gap_of_exactly_the_devkits_limit_is_decided_by_its_rounding():
    """1e-6 * t_last - 1e-6 * t_first in float64, as the devkit takes it: 1.5 s between
    timestamps near 1000 s comes out just under or over 1.5 depending on the digits."""
    scene = _hand_scene()
    scene.timestamps[4] = scene.timestamps[3] + 1.5  # instance 4's last step now 1.5 s
    us = [int(round(t * 1e6)) for t in scene.timestamps]
    gap = 1e-6 * us[4] - 1e-6 * us[3]
    got = with_devkit_velocities(scene).boxes[4][1, 7:9]
    assert np.isnan(got).all() == (gap > 1.5)


def test_synthetic_velocities_equal_what_the_reader_reads_from_their_export(tiny_train, exported):
    """`sparsekit eval` of a synthetic recipe scores the velocities the devkit scores on its
    export: every box's, matched by its global centre, to float32 precision."""
    from sparsekit.data.nuscenes_reader import read_nuscenes

    read = {s.name: s for s in read_nuscenes(exported, "v1.0-mini")}
    derived = [with_devkit_velocities(s) for s in tiny_train]
    compared = lone = differ = 0
    for scene in derived:
        other = read[scene.name]
        world = next(s for s in tiny_train if s.name == scene.name)
        for f in range(len(scene)):
            assert other.sample_tokens[f] == scene.sample_tokens[f]

            def centres(s, f=f):
                b = s.boxes[f].astype(np.float64)
                return (np.c_[b[:, :3], np.ones(len(b))] @ s.ego_pose[f].T)[:, :2]

            mine, theirs = centres(scene), centres(other)
            for k in range(len(mine)):
                j = int(np.argmin(np.linalg.norm(theirs - mine[k], axis=1)))
                assert np.linalg.norm(theirs[j] - mine[k]) < 1e-4
                np.testing.assert_allclose(
                    scene.boxes[f][k, 7:9], other.boxes[f][j, 7:9], atol=1e-4, equal_nan=True
                )
                compared += 1
                lone += int(np.isnan(scene.boxes[f][k, 7]))
                differ += int(
                    np.nan_to_num(abs(world.boxes[f][k, 7:9] - scene.boxes[f][k, 7:9])).max() > 1e-3
                )
    # The split has boxes whose devkit velocity is NaN or differs from the world's: the
    # comparison would see a reader that kept the world's.
    assert compared > 20 and lone > 0 and differ > 0


def test_the_gt_file_carries_the_devkits_velocities(tmp_path):
    scene = _hand_scene()
    gt = json.loads(write_ground_truth([scene], tmp_path / "gt.json").read_text())
    # Instance 1 at frame 1 (ego at the origin facing +x): the centred 4 m/s along x.
    box = next(b for b in gt["results"]["s1"] if b["translation"][0] == 1.0)
    np.testing.assert_allclose(box["velocity"], [4.0, 0.0], atol=1e-5)
