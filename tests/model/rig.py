"""A test camera rig: cameras at the ego origin looking along ego +x."""

from __future__ import annotations

import torch

from sparsekit.model.deformable import Cameras


def forward_camera(views: int = 1, h: int = 32, w: int = 64, focal: float = 32.0) -> Cameras:
    """`views` identical cameras at the ego origin looking along ego +x (OpenCV axes), with
    `focal` px and the principal point at the image centre."""
    k = torch.tensor([[focal, 0.0, (w - 1) / 2], [0.0, focal, (h - 1) / 2], [0.0, 0.0, 1.0]])
    ext = torch.eye(4)
    # camera x = -ego y, camera y = -ego z, camera z = ego x
    ext[:3, :3] = torch.tensor([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    return Cameras(k.expand(1, views, 3, 3), ext.expand(1, views, 4, 4), (h, w))
