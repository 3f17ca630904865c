"""Decoded boxes stay real boxes whatever the regression head emits."""

from __future__ import annotations

import math

import torch

from sparsekit.model.boxes import decode_boxes


def test_a_log_size_far_below_zero_decodes_to_a_positive_size() -> None:
    """Before, a log size below about -104 gave a size of exactly 0 in float32, and the
    submission written from it was refused by the box file's size check."""
    encoded = torch.tensor([[1.0, 2.0, 0.5, -200.0, -104.0, 0.0, 0.0, 1.0, 0.0, 0.0]])
    size = decode_boxes(encoded)[0, 3:6]
    assert (size > 0).all()
    assert math.isclose(float(size[0]), math.exp(-20.0), rel_tol=1e-6)
    assert math.isclose(float(size[2]), 1.0)


def test_a_log_size_far_above_zero_is_capped() -> None:
    encoded = torch.tensor([[0.0, 0.0, 0.0, 50.0, 6.0, 5.0, 0.0, 1.0, 0.0, 0.0]])
    size = decode_boxes(encoded)[0, 3:6]
    assert torch.allclose(size, torch.tensor([math.exp(6.0), math.exp(6.0), math.exp(5.0)]))
