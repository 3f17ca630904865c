"""Box encoding for regression, and reference points normalised to the detection range.

Boxes inside sparsekit are rows `[x, y, z, l, w, h, yaw, vx, vy]` in the ego frame (see
`sparsekit.classes`). The decoder regresses the *encoded* layout
`[x, y, z, log l, log w, log h, sin yaw, cos yaw, vx, vy]` (metric centre, log sizes), which is
what the L1 loss and the Hungarian L1 cost compare, as in DETR3D's `normalize_bbox`.
"""

from __future__ import annotations

import torch
from torch import Tensor

ENCODED_DIM = 10
# Positions inside the encoded layout.
CENTER = slice(0, 3)
LOG_SIZE = slice(3, 6)
SIN, COS = 6, 7
VELOCITY = slice(8, 10)
# Decoded sizes stay within e^-20 (2e-9 m) and e^6 (403 m).
MIN_LOG_SIZE, MAX_LOG_SIZE = -20.0, 6.0


def inverse_sigmoid(x: Tensor, eps: float = 1e-5) -> Tensor:
    """`logit(x)`, clamped so that points on the range's border stay finite."""
    x = x.clamp(0.0, 1.0)
    return torch.log(x.clamp(min=eps) / (1.0 - x).clamp(min=eps))


def normalize_points(points: Tensor, pc_range: tuple[float, ...]) -> Tensor:
    """Metric points `[..., 3]` to `[0, 1]^3` over `pc_range` `(x0, y0, z0, x1, y1, z1)`."""
    lo = points.new_tensor(pc_range[:3])
    hi = points.new_tensor(pc_range[3:])
    return (points - lo) / (hi - lo)


def denormalize_points(points: Tensor, pc_range: tuple[float, ...]) -> Tensor:
    """Inverse of `normalize_points`."""
    lo = points.new_tensor(pc_range[:3])
    hi = points.new_tensor(pc_range[3:])
    return points * (hi - lo) + lo


def encode_boxes(boxes: Tensor) -> Tensor:
    """Boxes `[..., 9]` to the regression layout `[..., 10]`."""
    x, size, yaw, vel = boxes[..., :3], boxes[..., 3:6], boxes[..., 6:7], boxes[..., 7:9]
    return torch.cat([x, size.clamp(min=1e-3).log(), yaw.sin(), yaw.cos(), vel], -1)


def decode_boxes(encoded: Tensor) -> Tensor:
    """The regression layout `[..., 10]` back to boxes `[..., 9]`."""
    yaw = torch.atan2(encoded[..., SIN], encoded[..., COS]).unsqueeze(-1)
    # Sizes are clamped so that an untrained head can emit neither overflowing boxes nor ones
    # of size 0 (below about e^-103 a float32 exp is 0, which no box file accepts).
    size = encoded[..., LOG_SIZE].clamp(min=MIN_LOG_SIZE, max=MAX_LOG_SIZE).exp()
    return torch.cat([encoded[..., CENTER], size, yaw, encoded[..., VELOCITY]], -1)


__all__ = [
    "CENTER",
    "COS",
    "ENCODED_DIM",
    "LOG_SIZE",
    "SIN",
    "VELOCITY",
    "decode_boxes",
    "denormalize_points",
    "encode_boxes",
    "inverse_sigmoid",
    "normalize_points",
]
