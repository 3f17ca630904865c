"""Ground truth for the evaluation: per-sample arrays and the GT JSON file."""

from __future__ import annotations

import json

import numpy as np

from sparsekit.data.ground_truth import samples, write_ground_truth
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
