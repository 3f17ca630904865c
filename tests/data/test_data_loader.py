"""Sample order: streaming slots walk scenes frame by frame; shuffled and val orders."""

from __future__ import annotations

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
