"""Sample order: streaming slots walk scenes frame by frame; shuffled and val orders."""

from __future__ import annotations

import numpy as np
import torch

from sparsekit.data.loader import ShuffleBatchSampler, StreamBatchSampler, train_loader, val_loader


def test_stream_slots_walk_consecutive_frames_and_start_scenes_at_frame_zero():
    lengths = [3, 2, 4, 3]
    starts = [0, 3, 5, 9]
    batches = list(StreamBatchSampler(lengths, 2, seed=1))
    assert all(len(b) == 2 for b in batches)
    for slot in range(2):
        walk = [b[slot] for b in batches]
        for prev, cur in zip(walk, walk[1:], strict=False):
            assert cur == prev + 1 or cur in starts
        assert walk[0] in starts


def test_clips_cut_scenes_into_short_runs_of_consecutive_frames_in_random_order():
    lengths = [7, 5, 6]
    scenes = [range(0, 7), range(7, 12), range(12, 18)]
    sampler = StreamBatchSampler(lengths, 1, seed=3, clip_frames=3)
    clips = sampler._runs(np.random.default_rng([3, 0]))
    assert sum(len(c) for c in clips) == 18 and max(len(c) for c in clips) == 3
    for clip in clips:
        assert clip == list(range(clip[0], clip[0] + len(clip)))  # consecutive frames
        assert any(set(clip) <= set(r) for r in scenes)  # of one scene
    walk = [b[0] for b in sampler]
    assert sorted(walk) == list(range(18))  # every frame once per epoch
    scene_of = [next(i for i, r in enumerate(scenes) if w in r) for w in walk]
    switches = sum(a != b for a, b in zip(scene_of, scene_of[1:], strict=False))
    assert switches > len(scenes) - 1  # clips of different scenes interleave


def test_stream_sampler_shards_slots_across_processes_without_overlap():
    lengths = [4] * 6
    a = list(StreamBatchSampler(lengths, 1, seed=2, rank=0, world_size=2))
    b = list(StreamBatchSampler(lengths, 1, seed=2, rank=1, world_size=2))
    assert len(a) == len(b) > 0
    assert not {i for x in a for i in x} & {i for x in b for i in x}


def test_stream_order_changes_with_the_epoch():
    s = StreamBatchSampler([2] * 8, 1, seed=0)
    first = list(s)
    s.set_epoch(1)
    assert list(s) != first


def test_shuffle_sampler_gives_full_distinct_batches():
    batches = list(ShuffleBatchSampler(10, 3, seed=0))
    assert len(batches) == 3 and all(len(b) == 3 for b in batches)
    assert len({i for b in batches for i in b}) == 9


def test_train_loader_streams_and_val_loader_walks_every_frame_in_order(tiny_config, tiny_train):
    loader = train_loader(tiny_config, batch_size=2, scenes=tiny_train)
    frames = [b["frame"].tolist() for b in loader]
    assert frames == [[0, 0], [1, 1], [2, 2], [3, 3]]
    val = list(val_loader(tiny_config, scenes=tiny_train))
    assert [int(b["frame"][0]) for b in val] == [0, 1, 2, 3, 0, 1, 2, 3]


def test_samples_carry_the_previous_keyframe_pose_for_ego_motion(tiny_config, tiny_train):
    val = list(val_loader(tiny_config, scenes=tiny_train))
    assert torch.equal(val[0]["prev_ego_pose"], val[0]["ego_pose"])  # a scene's first frame
    assert torch.equal(val[0]["prev_timestamp"], val[0]["timestamp"])
    for prev, cur in zip(val[:3], val[1:4], strict=True):
        assert torch.equal(cur["prev_ego_pose"], prev["ego_pose"])
        assert torch.equal(cur["prev_timestamp"], prev["timestamp"])
    assert cur["prev_ego_pose"].dtype == torch.float64 and cur["prev_ego_pose"].shape == (1, 4, 4)
