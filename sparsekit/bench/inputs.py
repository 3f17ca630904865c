"""Inputs for timing: a batch of one sample shaped like the recipe's data, frame after frame."""

from __future__ import annotations

from typing import Any

import torch

from sparsekit.data.cameras import nuscenes_rig
from sparsekit.model.config import DetectorConfig


def bench_batch(cfg: DetectorConfig, frame: int, seed: int = 0) -> dict[str, Any]:
    """One sample of random images with the nuScenes-like rig; `frame` > 0 continues a scene
    (so the temporal memory is in use, as in steady-state streaming)."""
    h, w = cfg.image_size
    rig = nuscenes_rig(h, w)
    if rig.intrinsics.shape[0] != cfg.views:
        raise ValueError(
            f"views: the benchmark rig has {rig.intrinsics.shape[0]} cameras, the model {cfg.views}"
        )
    g = torch.Generator().manual_seed(seed + frame)
    pose = torch.eye(4, dtype=torch.float64).unsqueeze(0)
    pose[0, 0, 3] = 5.0 * frame  # 10 m/s at 2 Hz
    prev = pose.clone()
    prev[0, 0, 3] = 5.0 * max(frame - 1, 0)
    return {
        "images": torch.rand(1, cfg.views, 3, h, w, generator=g),
        "intrinsics": torch.from_numpy(rig.intrinsics).float().unsqueeze(0),
        "extrinsics": torch.from_numpy(rig.cam_from_ego).float().unsqueeze(0),
        "ego_pose": pose,
        "timestamp": torch.tensor([0.5 * frame], dtype=torch.float64),
        "prev_ego_pose": prev,
        "prev_timestamp": torch.tensor([0.5 * max(frame - 1, 0)], dtype=torch.float64),
        "scene": ["bench"],
        "frame": torch.tensor([frame]),
        "sample_token": [f"bench-{frame}"],
    }
