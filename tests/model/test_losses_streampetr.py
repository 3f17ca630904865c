"""The set losses where StreamPETR's head fixes a rule: the matching cost weighs coordinates by
the code weights, and a target without a velocity (NaN, as the nuScenes devkit's
`box_velocity` gives a lone annotation) is regressed on what it has.

StreamPETR (`streampetr_head.py`, `hungarian_assigner_3d.py`): the assigner multiplies the
predicted and the target boxes by the code weights before the L1 cost over the first 8
coordinates; `loss_single` keeps only the finite targets in the box regression.
"""

from __future__ import annotations

import math

import torch

from sparsekit.model.config import LossConfig
from sparsekit.model.losses import Targets, denoise_loss, hungarian_match, set_loss

WEIGHTS = (2.0, 2.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.2, 0.2)  # StreamPETR's nuScenes weights


def test_the_matching_cost_weighs_the_coordinates_as_the_regression_does() -> None:
    """Each prediction is 1 m off one target in x with the other's length, or 2 m off the
    other in x with its length: doubling x (StreamPETR's weights) flips which pairing is cheaper.
    """
    gt = torch.zeros(2, 10)
    gt[1, 0] = 3.0
    gt[0, 3], gt[1, 3] = 1.0, 2.5
    pred = torch.zeros(2, 10)
    pred[0, 0], pred[0, 3] = 1.0, 2.5
    pred[1, 0], pred[1, 3] = 2.0, 1.0
    # L1 over x and the length (the other coordinates agree), keyed by the targets of
    # predictions 0 and 1: straight (0, 1) is 1 m + 1.5 twice, crossed (1, 0) 2 m + 0 twice.
    weighted = {(0, 1): 2 * 1 + 1.5 + 2 * 1 + 1.5, (1, 0): 2 * 2 + 0 + 2 * 2 + 0}
    plain = {(0, 1): 1 + 1.5 + 1 + 1.5, (1, 0): 2 + 0 + 2 + 0}
    want_weighted = min(weighted, key=weighted.__getitem__)  # targets of predictions 0 and 1
    want_plain = min(plain, key=plain.__getitem__)
    assert want_weighted != want_plain  # the case tells the two rules apart
    target = Targets(labels=torch.tensor([0, 0]), boxes=gt)
    logits = torch.zeros(2, 10)
    _, cols = hungarian_match(logits, pred, target, LossConfig(code_weights=WEIGHTS))
    assert tuple(cols.tolist()) == want_weighted
    ones = (1.0,) * 10
    _, cols = hungarian_match(logits, pred, target, LossConfig(code_weights=ones))
    assert tuple(cols.tolist()) == want_plain


def test_a_target_without_velocity_is_regressed_on_its_other_coordinates() -> None:
    """Before, one NaN velocity made the L1 loss NaN and stopped training on nuScenes."""
    cfg = LossConfig(code_weights=WEIGHTS, l1_weight=0.25)
    gt = torch.tensor([[1.0, 2.0, 0.5, 1.4, 0.7, 0.4, 0.0, 1.0, math.nan, math.nan]])
    pred = torch.tensor([[[1.5, 1.0, 0.5, 1.0, 0.7, 0.4, 0.1, 0.9, 3.0, -1.0]]], requires_grad=True)
    logits = torch.zeros(1, 1, 10)
    losses, _ = set_loss(logits, pred, [Targets(torch.tensor([4]), gt)], cfg, num_gt=1.0)
    # |dx| 0.5 * 2 + |dy| 1 * 2 + |dl| 0.4 + |sin| 0.1 + |cos| 0.1; the velocity adds nothing.
    want = 0.25 * (0.5 * 2 + 1.0 * 2 + 0.4 + 0.1 + 0.1)
    assert math.isclose(float(losses["l1"]), want, rel_tol=1e-6)
    losses["l1"].backward()
    grad = pred.grad[0, 0]
    assert torch.isfinite(grad).all()
    assert grad[8:].tolist() == [0.0, 0.0]
    assert math.isclose(float(grad[0]), 0.25 * 2, rel_tol=1e-6)  # d|1.5 - 1| * 2 * 0.25


def test_a_denoising_target_without_velocity_is_regressed_on_its_other_coordinates() -> None:
    cfg = LossConfig(code_weights=WEIGHTS, l1_weight=0.25, dn_weight=1.0)
    target = torch.tensor([[[0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0, 1.0, math.nan, 0.5]]])
    boxes = target.nan_to_num(0.0).clone()
    boxes[0, 0, 0] = 1.0  # 1 m off in x
    boxes[0, 0, 8] = 7.0  # any velocity: the target has none
    losses = denoise_loss(torch.zeros(1, 1, 10), boxes, torch.tensor([[2]]), target, cfg)
    assert math.isclose(float(losses["dn_l1"]), 0.25 * 2.0 * 1.0, rel_tol=1e-6)


def _count_in_process(rank: int, init: str, counts: list[int], out: str) -> None:
    import torch.distributed as dist

    from sparsekit.model.losses import mean_box_count

    dist.init_process_group("gloo", init_method=init, rank=rank, world_size=len(counts))
    try:
        targets = [
            Targets(torch.zeros(counts[rank], dtype=torch.long), torch.zeros(counts[rank], 10))
        ]
        with open(f"{out}.{rank}", "w") as f:
            f.write(repr(mean_box_count(targets)))
    finally:
        dist.destroy_process_group()


def test_the_box_count_is_the_mean_over_the_processes_of_a_distributed_run(tmp_path) -> None:
    """Processes holding 1 and 6 boxes both divide by 3.5: DDP's average of their gradients
    is then the gradient of the 7 boxes' loss over 7 (DETR's `num_boxes`), where dividing by
    1 and 6 would weigh the lone box six times the others."""
    import torch.multiprocessing as mp

    out = str(tmp_path / "count")
    init = f"file://{tmp_path / 'store'}"
    mp.spawn(_count_in_process, args=(init, [1, 6], out), nprocs=2, join=True)
    assert [float((tmp_path / f"count.{r}").read_text()) for r in (0, 1)] == [3.5, 3.5]


def test_alone_the_box_count_is_this_batchs_and_at_least_one() -> None:
    from sparsekit.model.losses import mean_box_count

    empty = Targets(torch.zeros(0, dtype=torch.long), torch.zeros(0, 10))
    three = Targets(torch.zeros(3, dtype=torch.long), torch.zeros(3, 10))
    assert mean_box_count([three, empty, three]) == 6.0
    assert mean_box_count([empty]) == 1.0
