"""A real detector small enough for a test pass, and one sample for it: the tiny preset on
two cameras (front and back, 1.5 m up) at 64 x 192 with 60 queries, five boxes with futures and
the ego driving +x."""

from __future__ import annotations

import math
from dataclasses import replace

import torch

from sparsekit.model.config import DetectorConfig


def small_config() -> DetectorConfig:
    """The tiny preset on two cameras at 64 x 192 with 60 queries: a fast real detector."""
    cfg = DetectorConfig.preset("tiny")
    decoder = replace(cfg.decoder, num_init_queries=40, num_propagated=20, image_queries=20)
    return replace(cfg, views=2, image_size=(64, 192), decoder=decoder)


def batch_for(cfg: DetectorConfig, seed: int = 0) -> dict:
    """One sample: two cameras (front, back), five boxes with futures, the ego driving +x."""
    g = torch.Generator().manual_seed(seed)
    v = cfg.views
    h, w = cfg.image_size
    intr = torch.tensor([[100.0, 0, w / 2], [0, 100.0, h / 2], [0, 0, 1]]).expand(1, v, 3, 3)
    extr = torch.zeros(1, v, 4, 4)
    for i in range(v):
        c, s = math.cos(2 * math.pi * i / v), math.sin(2 * math.pi * i / v)
        rot = torch.tensor([[-s, c, 0.0], [0, 0, -1.0], [c, s, 0]])
        extr[0, i, :3, :3] = rot
        extr[0, i, :3, 3] = -rot @ torch.tensor([1.0, 0, 1.5])
        extr[0, i, 3, 3] = 1
    xy = torch.tensor([[12.0, 0.0], [20.0, 5.0], [-10.0, -2.0], [8.0, 10.0], [30.0, -20.0]])
    boxes = torch.zeros(5, 9)
    boxes[:, :2], boxes[:, 2] = xy, 0.8
    boxes[:, 3:6] = torch.tensor([4.5, 1.9, 1.6])
    t = torch.arange(11) * 0.5
    future = torch.stack([xy[:, :1].expand(5, 11), xy[:, 1:].expand(5, 11), torch.zeros(5, 11)], -1)
    ego = torch.stack([6.0 * t, torch.zeros(11), torch.zeros(11)], -1)[None]
    return {
        "images": torch.rand(1, v, 3, h, w, generator=g),
        "intrinsics": intr.clone(),
        "extrinsics": extr,
        "ego_pose": torch.eye(4, dtype=torch.float64)[None],
        "prev_ego_pose": torch.eye(4, dtype=torch.float64)[None],
        "timestamp": torch.tensor([0.5], dtype=torch.float64),
        "prev_timestamp": torch.tensor([0.0], dtype=torch.float64),
        "scene": ["scene-0"],
        "frame": torch.tensor([0]),
        "sample_token": ["sample-0"],
        "boxes": [boxes],
        "labels": [torch.tensor([0, 0, 0, 5, 0])],
        "future": [future],
        "ego_future": ego,
    }
