"""Synthetic scenes: annotations consistent with poses, futures, visibility, and the cache."""

from __future__ import annotations

import sys
from dataclasses import replace

import numpy as np

from sparsekit.data.poses import invert, matrix_yaw, wrap_angle
from sparsekit.data.scene import ATTRIBUTES
from sparsekit.data.synthetic import split_folder, synthetic_split


def test_scene_has_the_configured_frames_views_and_image_files(tiny_config, tiny_train):
    assert len(tiny_train) == 2
    scene = tiny_train[0]
    assert len(scene) == 4 and len(scene.image_paths[0]) == 6
    assert scene.intrinsics.shape == (4, 6, 3, 3) and scene.extrinsics.shape == (4, 6, 4, 4)
    np.testing.assert_allclose(np.diff(scene.timestamps), 0.5)
    assert all(p.endswith(".jpg") for p in scene.image_paths[3])


def test_annotations_are_in_range_with_valid_fields(tiny_train):
    for scene in tiny_train:
        for f in range(len(scene)):
            boxes = scene.boxes[f]
            assert boxes.shape[1] == 9 and len(boxes) > 0
            assert np.all(np.hypot(boxes[:, 0], boxes[:, 1]) <= 62)
            assert np.all(boxes[:, 3:6] > 0)
            np.testing.assert_allclose(boxes[:, 2], boxes[:, 5] / 2, rtol=1e-5)
            assert set(scene.attributes[f]) <= set(ATTRIBUTES)
            assert np.all((scene.num_pts[f] == 0) == (scene.visibility[f] == 0))


def test_future_starts_at_the_box_and_agrees_with_the_next_frame(tiny_train):
    scene = tiny_train[0]
    for f in range(len(scene) - 1):
        fut, boxes = scene.future[f], scene.boxes[f]
        np.testing.assert_allclose(fut[:, 0, :2], boxes[:, :2], atol=1e-4)
        np.testing.assert_allclose(fut[:, 0, 2], boxes[:, 6], atol=1e-5)
        # Map the next frame's boxes into this frame's ego frame: they are the future's step 1.
        rel = invert(scene.ego_pose[f]) @ scene.ego_pose[f + 1]
        nxt = {int(i): b for i, b in zip(scene.instance[f + 1], scene.boxes[f + 1], strict=True)}
        for k, inst in enumerate(scene.instance[f]):
            if int(inst) in nxt:
                b = nxt[int(inst)]
                p = rel @ np.array([b[0], b[1], 0.0, 1.0])
                np.testing.assert_allclose(fut[k, 1, :2], p[:2], atol=1e-3)
                yaw = wrap_angle(b[6] + matrix_yaw(rel))
                assert abs(wrap_angle(fut[k, 1, 2] - yaw)) < 1e-4
        ego_step = rel[:3, 3]
        np.testing.assert_allclose(scene.ego_future[f, 1, :2], ego_step[:2], atol=1e-3)
        np.testing.assert_allclose(scene.ego_future[f, 0], 0, atol=1e-6)


def test_agents_seen_by_cameras_have_points_and_some_are_hidden(tiny_train):
    pts = np.concatenate([p for s in tiny_train for p in s.num_pts])
    assert (pts > 0).mean() > 0.4
    assert (pts == 0).any()


def test_second_request_reads_the_cache_and_matches(tiny_config, tiny_train):
    again = synthetic_split(tiny_config, "train", workers=1)
    for a, b in zip(tiny_train, again, strict=True):
        assert a.sample_tokens == b.sample_tokens
        for x, y in zip(a.boxes, b.boxes, strict=True):
            np.testing.assert_array_equal(x, y)
    assert (split_folder(tiny_config, "train") / "scene-0000" / "annotations.npz").exists()


def test_train_and_val_scenes_differ(tiny_config, tiny_train):
    val = synthetic_split(tiny_config, "val", workers=1)
    assert val[0].name == "synthetic-val-0000"
    assert not set(val[0].sample_tokens) & set(tiny_train[0].sample_tokens)
    assert not np.allclose(val[0].ego_pose[0], tiny_train[0].ego_pose[0])


def test_barely_visible_agents_get_zero_points(tiny_config, tiny_train):
    pts = np.concatenate([p for s in tiny_train for p in s.num_pts])
    assert tiny_config.min_visible_pixels == 8
    assert np.all((pts == 0) | (pts >= 8))


def test_generating_missing_scenes_shows_progress_and_a_cached_split_is_silent(
    tiny_config, tmp_path, capsys, monkeypatch
):
    config = replace(tiny_config, cache_dir=str(tmp_path), frames_per_scene=2)
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True, raising=False)  # a terminal
    synthetic_split(config, "val", workers=1)
    shown = capsys.readouterr().err
    assert "generating val scenes (cached in " in shown and "1/1" in shown
    synthetic_split(config, "val", workers=1)  # all cached: nothing to wait for
    assert capsys.readouterr().err == ""


def test_the_progress_is_for_a_terminal_only(tiny_config, tmp_path, capsys):
    # Piped (a log, a test's capture), a command's stderr holds its error line and nothing else.
    synthetic_split(replace(tiny_config, cache_dir=str(tmp_path), frames_per_scene=2), "val", 1)
    assert capsys.readouterr().err == ""
