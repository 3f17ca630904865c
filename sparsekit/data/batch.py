"""THE batch format: what every loader yields and what the detector consumes.

A batch of B samples, each seen by V cameras at H x W pixels, is a dict:

==================  ==========================  ==============================================
key                 type / shape                meaning
==================  ==========================  ==============================================
images              float32 [B, V, 3, H, W]     RGB in [0, 1], after resize/crop/augmentation
intrinsics          float32 [B, V, 3, 3]        pinhole matrices for `images` (pixel centres at
                                                integer coordinates, OpenCV convention)
extrinsics          float32 [B, V, 4, 4]        camera-from-ego: maps ego-frame homogeneous
                                                points to camera coordinates (+x right, +y
                                                down, +z forward)
ego_pose            float64 [B, 4, 4]           global-from-ego (nuScenes ego: +x forward,
                                                +y left, +z up)
timestamp           float64 [B]                 seconds
prev_ego_pose       float64 [B, 4, 4]           the previous keyframe's ego pose (the sample's
                                                own at frame 0): ego motion as inference has it
prev_timestamp      float64 [B]                 the previous keyframe's time (own at frame 0)
scene               list[str] (B)               scene name
frame               long [B]                    index of the keyframe in its scene; 0 starts
                                                a scene (reset the temporal memory)
sample_token        list[str] (B)               nuScenes sample token
boxes               list of float32 [M_b, 9]    ego-frame boxes [x, y, z, l, w, h, yaw, vx, vy]
                                                (sparsekit/classes.py: z at the box centre, l
                                                along the heading, velocity in m/s)
labels              list of long [M_b]          class ids into DETECTION_CLASSES
num_pts             list of long [M_b]          visibility proxy; 0 = seen by no camera (the
                                                evaluation drops those, as nuScenes does)
visibility          list of long [M_b]          nuScenes visibility level 1-4 (0 unknown)
attributes          list of list[str]           nuScenes attribute name per box ("" for cones
                                                and barriers)
instance            list of long [M_b]          instance ids, stable across a scene's frames
future              list of float32 [M_b,11,3]  [x, y, yaw] of each agent now and at the next
                                                ten keyframes (5 s), in this sample's ego
                                                frame; NaN where the agent is not annotated
ego_future          float32 [B, 11, 3]          the ego's own future poses, likewise (row 0 is
                                                the origin)
==================  ==========================  ==============================================

Agent sizes for relevance corridors are the boxes' l and w; the ego's is
`sparsekit.data.world.EGO_SIZE`. A single sample (what the Dataset returns) has the same
keys without the batch dimension (`images` `[V, 3, H, W]`, `boxes` `[M, 9]`, ...).

Augmentation changes pixels and intrinsics together, so that every ego-frame point projects
to the same image content before and after; a flip mirrors the world (boxes, futures,
cameras) as well as the images.
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np
import torch

from sparsekit.data.config import AugmentConfig

STACKED = (
    "images",
    "intrinsics",
    "extrinsics",
    "ego_pose",
    "timestamp",
    "prev_ego_pose",
    "prev_timestamp",
    "frame",
    "ego_future",
)
LISTED = (
    "scene",
    "sample_token",
    "boxes",
    "labels",
    "num_pts",
    "visibility",
    "attributes",
    "instance",
    "future",
)


def collate(samples: list[dict[str, Any]]) -> dict[str, Any]:
    """Stack per-sample dicts into THE batch format (variable-length fields become lists)."""
    # numpy copies in one thread; torch.stack's threaded copy stalls on a busy machine.
    batch: dict[str, Any] = {
        k: torch.from_numpy(np.stack([s[k].numpy() for s in samples])) for k in STACKED
    }
    batch.update({k: [s[k] for s in samples] for k in LISTED})
    return batch


def fit_affine(src_hw: tuple[int, int], dst_hw: tuple[int, int]) -> np.ndarray:
    """The 3x3 pixel map that resizes an image to the destination width and keeps its bottom.

    Like the crops used for nuScenes detection, the sky at the top is what gets cut.
    """
    (sh, sw), (dh, dw) = src_hw, dst_hw
    s = dw / sw
    return np.array([[s, 0.0, 0.0], [0.0, s, dh - s * sh], [0.0, 0.0, 1.0]])


def random_affine(
    cfg: AugmentConfig, hw: tuple[int, int], generator: torch.Generator | None = None
) -> tuple[np.ndarray, bool]:
    """A random scale-about-the-centre and shift (3x3 pixel map) and whether to flip."""
    h, w = hw
    u = torch.rand(4, generator=generator).double().numpy()
    lo, hi = cfg.scale
    s = lo + (hi - lo) * u[0]
    tx = (1 - s) * (w - 1) / 2 + (2 * u[1] - 1) * cfg.shift * w
    ty = (1 - s) * (h - 1) / 2 + (2 * u[2] - 1) * cfg.shift * h
    return np.array([[s, 0.0, tx], [0.0, s, ty], [0.0, 0.0, 1.0]]), bool(u[3] < cfg.flip)


def warp_views(
    images: list[np.ndarray], intrinsics: np.ndarray, affine: np.ndarray, out_hw: tuple[int, int]
) -> tuple[list[np.ndarray], np.ndarray]:
    """Apply a pixel map to every view: uint8 images `[h, w, 3]` -> `[H, W, 3]`, and `[V, 3, 3]`
    intrinsics. A point at pixel p before lands at `affine @ p` after, hence `K' = affine @ K`.

    OpenCV warps the uint8 pixels (an order of magnitude faster here than a float warp);
    outside the source image is black.
    """
    size = (out_hw[1], out_hw[0])
    if not np.allclose(affine, np.eye(3)) or images[0].shape[:2] != out_hw:
        images = [
            cv2.warpAffine(
                im, affine[:2], size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT
            )
            for im in images
        ]
    return images, affine @ intrinsics


def to_tensor(images: list[np.ndarray]) -> torch.Tensor:
    """uint8 views `[H, W, 3]` as float32 `[V, 3, H, W]` in [0, 1]."""
    # numpy, not torch: torch's threaded element-wise kernels stall on a busy two-core machine.
    out = np.empty((len(images), 3, *images[0].shape[:2]), dtype=np.float32)
    for v, im in enumerate(images):
        np.multiply(im.transpose(2, 0, 1), np.float32(1.0 / 255.0), out=out[v])
    return torch.from_numpy(out)


_MIRROR = torch.diag(torch.tensor([1.0, -1.0, 1.0, 1.0], dtype=torch.float64))


def flip_sample(sample: dict[str, Any], width: int) -> dict[str, Any]:
    """Mirror a sample left-right: the ego frame's y and every camera's x change sign.

    Boxes, futures and cameras are mirrored with the images, so projections stay consistent;
    `ego_pose` becomes global-from-mirrored-ego (determinant -1), which keeps the relative
    motion between the frames of a scene correct when the whole scene is flipped.
    """
    out = dict(sample)
    cam_mirror = torch.diag(torch.tensor([-1.0, 1.0, 1.0, 1.0]))
    out["extrinsics"] = cam_mirror @ sample["extrinsics"] @ _MIRROR.float()
    k = sample["intrinsics"].clone()
    # Flipping pixels u -> (W - 1) - u with camera x -> -x keeps K valid if cx -> W - 1 - cx.
    k[:, 0, 2] = (width - 1) - k[:, 0, 2]
    out["intrinsics"] = k
    out["images"] = sample["images"].flip(-1)
    out["ego_pose"] = sample["ego_pose"] @ _MIRROR
    if "prev_ego_pose" in sample:
        out["prev_ego_pose"] = sample["prev_ego_pose"] @ _MIRROR
    boxes = sample["boxes"].clone()
    boxes[:, 1], boxes[:, 6], boxes[:, 8] = -boxes[:, 1], -boxes[:, 6], -boxes[:, 8]
    out["boxes"] = boxes
    for key in ("future",):
        f = sample[key].clone()
        f[..., 1], f[..., 2] = -f[..., 1], -f[..., 2]
        out[key] = f
    ego = sample["ego_future"].clone()
    ego[..., 1], ego[..., 2] = -ego[..., 1], -ego[..., 2]
    out["ego_future"] = ego
    return out
