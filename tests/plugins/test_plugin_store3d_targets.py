"""SToRe3D's relevance targets (det from matches, plan from corridors) and relevance loss."""

from __future__ import annotations

import math

import torch
from sparsekit_plugins.store3d import SToRe3DConfig, SToRe3DStrategy
from sparsekit_plugins.store3d.targets import (
    RelevancePrediction,
    TokenPrediction,
    corridor_relevance,
    decoder_token_attention,
    matched_relevance,
    plan_gt_relevance,
    relevance_loss,
    token_relevance_loss,
)

from sparsekit.sparsity import AttentionTaps, SiteContext, SparsityState, Stream
from sparsekit.sparsity.losses import gaussian_focal_loss
from sparsekit.testing.conformance import SPEC, run_pass


def test_det_targets_are_the_matched_queries():
    matches = [
        (torch.tensor([3, 0]), torch.tensor([1, 0])),
        (torch.tensor([], dtype=torch.long), torch.tensor([], dtype=torch.long)),
    ]
    target = matched_relevance(matches, num_queries=5)
    assert torch.equal(target, torch.tensor([[1.0, 0, 0, 1, 0], [0, 0, 0, 0, 0]]))


def test_plan_targets_keep_only_queries_matched_to_relevant_agents():
    matches = [(torch.tensor([1, 2, 4]), torch.tensor([2, 0, 1]))]
    gt_relevant = [torch.tensor([True, False, True])]
    target = matched_relevance(matches, num_queries=5, gt_relevant=gt_relevant)
    # Query 1 <- gt 2 (relevant), query 2 <- gt 0 (relevant), query 4 <- gt 1 (not).
    assert torch.equal(target, torch.tensor([[0.0, 1, 1, 0, 0]]))


def _agent(x0, y0, vx, vy, length=4.5, width=1.9):
    """A box row and its 11-keyframe future for an agent moving at constant velocity."""
    t = torch.arange(11) * 0.5
    yaw = math.atan2(vy, vx) if (vx or vy) else 0.0
    future = torch.stack([x0 + vx * t, y0 + vy * t, torch.full_like(t, yaw)], -1)
    box = torch.tensor([x0, y0, 0.8, length, width, 1.6, yaw, vx, vy])
    return box, future


def _corridor_batch():
    """The ego drives +x at 8 m/s (40 m in 5 s). Agents, hand-placed against that corridor."""
    agents = [
        _agent(25.0, 0.0, 0.0, 0.0),  # stopped ahead in the ego's lane: relevant
        _agent(15.0, 12.0, 0.0, -3.0),  # crosses the ego's path from the left: relevant
        _agent(20.0, 6.0, 0.0, 0.0),  # parked 6 m to the side: gap ~3.9 m > 1.2, not relevant
        _agent(-30.0, 3.5, -8.0, 0.0),  # behind and driving away: not relevant
        _agent(44.0, 0.0, 0.0, 0.0),  # where the ego will be in 5 s: relevant (and, below,
        #                               outside the detection range)
    ]
    boxes = torch.stack([a[0] for a in agents])
    future = torch.stack([a[1] for a in agents])
    t = torch.arange(11) * 0.5
    ego = torch.stack([8.0 * t, torch.zeros(11), torch.zeros(11)], -1)
    return boxes, future, ego


def test_corridor_relevance_of_hand_made_corridors():
    boxes, future, ego = _corridor_batch()
    relevant = corridor_relevance(boxes, future, ego, d_min=1.2)
    assert relevant.tolist() == [True, True, False, False, True]
    # A wider margin takes in the parked car beside the corridor (gap 6 - 0.95 - 0.865).
    assert corridor_relevance(boxes, future, ego, d_min=4.5).tolist()[2]


def test_an_agent_without_a_future_is_not_relevant():
    boxes, future, ego = _corridor_batch()
    future[0] = float("nan")
    assert not corridor_relevance(boxes, future, ego, d_min=1.2)[0]


def test_plan_gt_relevance_follows_the_ground_truth_inside_the_range():
    boxes, future, ego = _corridor_batch()
    inside = torch.tensor([True, True, True, True, False])
    targets = {"batch": {"boxes": [boxes], "future": [future], "ego_future": ego[None]},
               "gt_inside": [inside]}  # fmt: skip
    assert plan_gt_relevance(targets, d_min=1.2)[0].tolist() == [True, True, False, False]


def test_relevance_loss_on_top_queries_supervises_those_and_the_relevant_ones():
    logits = torch.tensor([[2.0, -1.0, 0.5, -3.0, 1.0]], requires_grad=True)
    target = torch.tensor([[0.0, 1, 0, 0, 1]])
    pred = RelevancePrediction(logits, torch.arange(5)[None])
    loss = relevance_loss([pred], target, top=2)
    # The top two are queries 0 and 4; query 1 is relevant though ranked fourth.
    valid = torch.tensor([[True, True, False, False, True]])
    assert torch.equal(loss, gaussian_focal_loss(logits, target, valid=valid))
    loss.backward()
    assert (logits.grad[0, [2, 3]] == 0).all() and (logits.grad[0, [0, 1, 4]] != 0).all()
    assert logits.grad[0, 1] < 0  # the relevant query outside the top two is raised
    logits.grad = None
    relevance_loss([pred], target, top=None).backward()
    assert (logits.grad != 0).all()


def test_relevance_loss_is_the_gaussian_focal_loss_at_the_queries_positions():
    logits = torch.tensor([[0.3, -0.2, 1.5]])
    index = torch.tensor([[4, 0, 2]])  # a thinned stream: dense positions 4, 0, 2
    target = torch.tensor([[1.0, 0, 1, 0, 0]])
    loss = relevance_loss([RelevancePrediction(logits, index)], target, top=None)
    assert torch.allclose(loss, gaussian_focal_loss(logits, torch.tensor([[0.0, 1, 1]])))


def test_strategy_losses_weight_the_relevance_loss_by_lambda_rel():
    losses = {}
    for weight in (1.0, 3.0):
        config = SToRe3DConfig(tkr=0.5, lambda_rel=weight, warmup="flat")
        config.validate()
        torch.manual_seed(0)
        s = SToRe3DStrategy(config, SPEC)
        result = run_pass(s, training=True, identity=False)
        matches = [(torch.tensor([0, 7, 9]), torch.tensor([0, 1, 2]))] * 2
        losses[weight] = s.losses(result.state, {"matches": matches})["relevance"]
    assert torch.allclose(losses[3.0], 3 * losses[1.0])


def test_without_matches_there_is_no_relevance_loss():
    s = SToRe3DStrategy(SToRe3DConfig(tkr=0.5), SPEC)
    state = SparsityState()
    s.policies["decoder"].scorer(
        Stream.dense(torch.randn(2, 40, 32), {"ref": torch.zeros(2, 40, 3)}),
        SiteContext(kind="decoder", layer=1, spec=SPEC),
        state,
    )
    assert "relevance" not in s.losses(state, {"batch": {}})


def cell_uv(row: int, col: int, grid: tuple[int, int]) -> list[float]:
    """The normalised image position of a token cell's centre."""
    rows, cols = grid
    return [(col + 0.5) / cols * 2 - 1, (row + 0.5) / rows * 2 - 1]


def two_layer_taps() -> list[tuple[torch.Tensor, AttentionTaps]]:
    """Two decoder layers over a 4-query layout, two views of 2 x 3 tokens, two samples each.

    Layer 0 processes queries 0, 2, 3: query 2 puts 0.75 on view 1's cell (1, 2) and 0.25 on
    view 0's cell (0, 0); query 3 is seen by no camera. Layer 1 processes queries 2 and 0
    (in that order): query 2 puts all its weight on view 0's cell (0, 1).
    """
    g = (2, 3)
    first = AttentionTaps(
        view=torch.tensor([[[0, 0], [1, 0], [0, 0]]]),
        uv=torch.tensor([[[cell_uv(0, 0, g)] * 2,
                          [cell_uv(1, 2, g), cell_uv(0, 0, g)],
                          [[3.0, 3.0]] * 2]]),
        weight=torch.tensor([[[0.5, 0.5], [0.75, 0.25], [0.0, 0.0]]]),
    )  # fmt: skip
    second = AttentionTaps(
        view=torch.tensor([[[0, 0], [1, 1]]]),
        uv=torch.tensor([[[cell_uv(0, 1, g)] * 2, [cell_uv(1, 1, g)] * 2]]),
        weight=torch.tensor([[[0.5, 0.5], [0.5, 0.5]]]),
    )
    return [(torch.tensor([[0, 2, 3]]), first), (torch.tensor([[2, 0]]), second)]


def test_decoder_token_attention_averages_the_top_queries_over_their_layers():
    target = decoder_token_attention(
        two_layer_taps(), torch.tensor([[2, 3]]), num_queries=4, views=2, grid=(2, 3)
    )
    # Query 2 (two layers): (0.75 at view 1 cell 5, 0.25 at view 0 cell 0) and 1.0 at view 0
    # cell 1, halved; query 3 was seen by no camera; query 0 is not a top query.
    expected = torch.zeros(1, 12)
    expected[0, 6 + 5], expected[0, 0], expected[0, 1] = 0.375, 0.125, 0.5
    assert torch.allclose(target, expected)


def test_decoder_token_attention_of_unseen_top_queries_is_zero():
    target = decoder_token_attention(
        two_layer_taps(), torch.tensor([[3]]), num_queries=4, views=2, grid=(2, 3)
    )
    assert torch.equal(target, torch.zeros(1, 12))


def test_token_relevance_loss_is_the_kl_divergence_on_each_sites_tokens():
    target = decoder_token_attention(
        two_layer_taps(), torch.tensor([[2, 3]]), num_queries=4, views=2, grid=(2, 3)
    )
    # Rows are views: view 0 keeps tokens 0 and 1, view 1 tokens 5 and 4 (mass 0.125, 0.5,
    # 0.375, 0: all of it), each predicted at 1/4.
    flat = TokenPrediction(torch.full((2, 2), math.log(0.25)), torch.tensor([[0, 1], [5, 4]]))
    # Tokens 2 (view 0) and 3 (view 1) carry no target mass: that site adds nothing.
    empty = TokenPrediction(torch.zeros(2, 1), torch.tensor([[2], [3]]))
    expected = sum(t * math.log(t / 0.25) for t in (0.125, 0.5, 0.375))
    loss = token_relevance_loss([flat, empty], target, views=2, tokens=6)
    assert loss is not None and abs(float(loss) - expected) < 1e-6
    assert token_relevance_loss([empty], target, views=2, tokens=6) is None
    # On a subset the target is renormalised over it: a prediction equal to it costs nothing.
    part = TokenPrediction(
        torch.log(torch.tensor([[0.125 / 0.5], [0.375 / 0.5]])), torch.tensor([[0], [5]])
    )
    assert abs(float(token_relevance_loss([part], target, views=2, tokens=6))) < 1e-6
