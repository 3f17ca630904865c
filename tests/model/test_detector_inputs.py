"""Bad input to the detector: a clear `UserError` before any compute."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch
from test_detector_pipeline import make_batch, small_config

from sparsekit.errors import UserError
from sparsekit.model.detector import Detector


@pytest.fixture(scope="module")
def detector() -> Detector:
    torch.manual_seed(0)
    return Detector(small_config()).eval()


def check(detector: Detector, batch: dict, key: str, *words: str) -> None:
    with pytest.raises(UserError) as err:
        detector(batch)
    assert err.value.key == key
    for word in words:
        assert word in err.value.message
    # Nothing ran: the memory was never read for this batch.
    assert detector.memory._slots is None


def test_wrong_camera_count_names_expected_and_given_views(detector: Detector) -> None:
    batch = make_batch()
    batch["images"] = batch["images"][:, :5]
    check(detector, batch, "images", "6 camera views", "got 5")


def test_wrong_image_size_names_the_model_size(detector: Detector) -> None:
    batch = make_batch()
    batch["images"] = torch.zeros(2, 6, 3, 64, 160)
    check(detector, batch, "images", "64x176", "64x160")


def test_wrong_calibration_shape_names_the_field(detector: Detector) -> None:
    batch = make_batch()
    batch["intrinsics"] = batch["intrinsics"][..., :2, :]
    check(detector, batch, "intrinsics", "[2, 6, 3, 3]", "[2, 6, 2, 3]")
    batch = make_batch()
    batch["extrinsics"] = batch["extrinsics"][:, :4]
    check(detector, batch, "extrinsics", "[2, 6, 4, 4]")


def test_a_missing_field_is_named(detector: Detector) -> None:
    batch = make_batch()
    del batch["ego_pose"]
    check(detector, batch, "ego_pose", "no 'ego_pose'")


def test_per_sample_lists_must_match_the_batch(detector: Detector) -> None:
    batch = make_batch()
    batch["scene"] = batch["scene"][:1]
    check(detector, batch, "scene", "expected 2 entries", "got 1")


def test_losses_without_ground_truth_say_so(detector: Detector) -> None:
    batch = make_batch()
    with torch.no_grad():
        out = detector(batch)
    detector.reset_memory()
    del batch["boxes"]
    with pytest.raises(UserError, match="ground truth"):
        detector.losses(out, batch)


def test_a_checkpoint_of_another_architecture_is_refused_before_loading() -> None:
    torch.manual_seed(0)
    small = Detector(small_config())
    cfg = small_config()
    wider = Detector(replace(cfg, decoder=replace(cfg.decoder, num_init_queries=50)))
    before = small.anchors.detach().clone()
    with pytest.raises(UserError) as err:
        small.load_state_dict(wider.state_dict())
    assert err.value.key == "checkpoint"
    assert "anchors: checkpoint [50, 3], model [40, 3]" in err.value.message
    assert torch.equal(small.anchors, before)
    state = small.state_dict()
    del state["decoder.layers.0.ffn.0.weight"]
    with pytest.raises(UserError, match="missing keys"):
        small.load_state_dict(state)
