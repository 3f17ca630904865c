import math

import torch

from sparsekit.sparsity.losses import gaussian_focal_loss


def test_gaussian_focal_loss_matches_the_hand_formula():
    logits = torch.tensor([0.0, 2.0, -1.0])
    target = torch.tensor([1.0, 0.5, 0.0])
    p = torch.sigmoid(logits).tolist()
    pos = -math.log(p[0]) * (1 - p[0]) ** 2
    neg1 = -math.log(1 - p[1]) * p[1] ** 2 * (1 - 0.5) ** 4
    neg2 = -math.log(1 - p[2]) * p[2] ** 2 * 1.0
    expected = (pos + neg1 + neg2) / 1
    assert math.isclose(gaussian_focal_loss(logits, target).item(), expected, rel_tol=1e-6)


def test_gaussian_focal_loss_respects_the_valid_mask_and_has_gradients():
    logits = torch.tensor([3.0, -3.0, 5.0], requires_grad=True)
    target = torch.tensor([1.0, 0.0, 0.0])
    masked = gaussian_focal_loss(logits, target, valid=torch.tensor([True, True, False]))
    full = gaussian_focal_loss(logits, target)
    assert masked < full
    masked.backward()
    assert logits.grad[2] == 0 and logits.grad[0] < 0
