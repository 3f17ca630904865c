"""Batches: THE format's shapes and dtypes, and augmentation that keeps calibration right."""

from __future__ import annotations

import numpy as np
import torch

from sparsekit.data.batch import collate, flip_sample, random_affine, warp_views
from sparsekit.data.config import AugmentConfig
from sparsekit.data.loader import MultiViewDataset


def project(k, e, p):
    cam = e @ torch.cat([p, torch.ones(1)])
    uvw = k @ cam[:3]
    return uvw[:2] / uvw[2]


def test_collated_batch_has_the_documented_shapes_and_dtypes(tiny_train):
    ds = MultiViewDataset(tiny_train, (64, 176))
    batch = collate([ds[0], ds[5]])
    assert batch["images"].shape == (2, 6, 3, 64, 176) and batch["images"].dtype == torch.float32
    assert batch["images"].min() >= 0.0 and batch["images"].max() <= 1.0
    assert batch["intrinsics"].shape == (2, 6, 3, 3)
    assert batch["extrinsics"].shape == (2, 6, 4, 4)
    assert batch["ego_pose"].shape == (2, 4, 4) and batch["ego_pose"].dtype == torch.float64
    assert batch["timestamp"].dtype == torch.float64
    assert batch["frame"].tolist() == [0, 1] and batch["frame"].dtype == torch.long
    assert batch["ego_future"].shape == (2, 11, 3)
    assert batch["scene"] == [tiny_train[0].name, tiny_train[1].name]
    for b in range(2):
        m = len(batch["boxes"][b])
        assert batch["boxes"][b].shape == (m, 9) and batch["labels"][b].shape == (m,)
        assert batch["future"][b].shape == (m, 11, 3) and len(batch["attributes"][b]) == m


def test_warp_moves_image_content_where_the_new_intrinsics_project():
    k = torch.tensor([[[100.0, 0, 87.5], [0, 100.0, 31.5], [0, 0, 1]]])
    e = torch.eye(4)[None]
    point = torch.tensor([0.3, 0.1, 2.0])
    u, v = project(k[0], e[0], point)
    img = np.zeros((64, 176, 3), dtype=np.uint8)
    img[int(round(v.item())), int(round(u.item()))] = 255
    gen = torch.Generator().manual_seed(3)
    affine, _ = random_affine(AugmentConfig(scale=(1.2, 1.3), shift=0.05), (64, 176), gen)
    out, k2 = warp_views([img], k.numpy().astype(np.float64), affine, (64, 176))
    u2, v2 = project(torch.as_tensor(k2[0], dtype=torch.float32), e[0], point)
    peak = np.argwhere(out[0][..., 0] == out[0][..., 0].max())[0]
    assert abs(peak[0] - v2.item()) <= 1.0 and abs(peak[1] - u2.item()) <= 1.0
    assert not np.isclose(u2.item(), u.item())


def test_augmented_dataset_projects_box_centres_consistently(tiny_train):
    torch.manual_seed(0)
    plain = MultiViewDataset(tiny_train, (64, 176))[1]
    aug = MultiViewDataset(tiny_train, (64, 176), AugmentConfig(scale=(1.3, 1.3), shift=0.0))[1]
    k0, k1 = plain["intrinsics"][0], aug["intrinsics"][0]
    assert torch.allclose(k1[:2, :2], 1.3 * k0[:2, :2])
    p = torch.tensor([20.0, 1.0, 0.5])
    e = plain["extrinsics"][0]
    u0, v0 = project(k0, e, p)
    u1, v1 = project(k1, e, p)
    centre = torch.tensor([(176 - 1) / 2, (64 - 1) / 2])
    np.testing.assert_allclose(
        (torch.stack([u1, v1]) - centre).numpy(),
        (1.3 * (torch.stack([u0, v0]) - centre)).numpy(),
        atol=1e-3,
    )


def test_flip_mirrors_boxes_and_cameras_so_projections_flip_in_the_image(tiny_train):
    sample = MultiViewDataset(tiny_train, (64, 176))[0]
    flipped = flip_sample(sample, 176)
    b, fb = sample["boxes"][0], flipped["boxes"][0]
    assert torch.isclose(fb[1], -b[1]) and torch.isclose(fb[6], -b[6])
    p = torch.tensor([15.0, 2.0, 0.8])
    q = p * torch.tensor([1.0, -1.0, 1.0])
    u, v = project(sample["intrinsics"][0], sample["extrinsics"][0], p)
    fu, fv = project(flipped["intrinsics"][0], flipped["extrinsics"][0], q)
    assert torch.isclose(fu, 175 - u, atol=1e-3) and torch.isclose(fv, v, atol=1e-3)
    assert torch.equal(flipped["images"], sample["images"].flip(-1))


def test_a_box_centre_shows_the_same_colour_before_and_after_augmentation(tiny_train):
    torch.manual_seed(1)
    plain = MultiViewDataset(tiny_train, (64, 176))[0]
    aug = MultiViewDataset(tiny_train, (64, 176), AugmentConfig(scale=(1.25, 1.25), shift=0.03))[0]
    checked = 0
    for k in np.argsort(-plain["num_pts"].numpy())[:6]:
        p = plain["boxes"][k, :3]
        for v in range(6):
            e = plain["extrinsics"][v]
            if (e @ torch.cat([p, torch.ones(1)]))[2] < 3.0:
                continue
            u0, v0 = project(plain["intrinsics"][v], e, p).round().long().tolist()
            u1, v1 = project(aug["intrinsics"][v], e, p).round().long().tolist()
            if not (2 <= u0 < 174 and 2 <= v0 < 62 and 2 <= u1 < 174 and 2 <= v1 < 62):
                continue
            a = plain["images"][v, :, v0, u0]
            b = aug["images"][v, :, v1, u1]
            assert (a - b).abs().max() < 0.15, (k, v, a, b)
            checked += 1
    assert checked >= 2
