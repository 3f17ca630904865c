import torch

from sparsekit.sparsity import (
    DropBuffer,
    MergeBuffer,
    Routing,
    SparsityState,
    StoreBuffer,
    Stream,
)
from sparsekit.sparsity.routers import split_by_keep_mask


def split(b, n, keep_positions):
    mask = torch.zeros(b, n, dtype=torch.bool)
    mask[:, keep_positions] = True
    keep, rest = split_by_keep_mask(mask)
    return Routing(keep=keep, rest=rest)


def test_store_then_reactivate_restores_a_dense_tensor_bit_exactly():
    x = torch.randn(3, 12, 5)
    s = Stream.dense(x, {"pos": torch.randint(0, 9, (3, 12, 2))})
    state = SparsityState()
    buf = StoreBuffer()
    a = buf.split(s, split(3, 12, [0, 4, 5, 9]), torch.zeros(3, 12), state, "backbone")
    a2 = buf.split(a, split(3, 4, [1, 3]), torch.zeros(3, 4), state, "backbone")
    assert a2.count == 2 and a2.index.tolist()[0] == [4, 9]
    back = buf.reactivate(a2, state, "backbone")
    assert torch.equal(back.x, x) and torch.equal(back.index, s.index)
    assert torch.equal(back.fields["pos"], s.fields["pos"])
    assert torch.equal(back.scatter_dense(), x)
    assert "backbone" not in state.stash


def test_store_buffer_keeps_latest_features_of_active_items():
    x = torch.randn(1, 6, 2)
    state = SparsityState()
    buf = StoreBuffer()
    a = buf.split(Stream.dense(x), split(1, 6, [1, 2]), torch.zeros(1, 6), state, "q")
    a = a.with_x(a.x + 1)
    back = buf.reactivate(a, state, "q")
    expected = x.clone()
    expected[:, [1, 2]] += 1
    assert torch.equal(back.x, expected)


def test_straight_through_mask_reaches_the_stored_items_too():
    # m * x for kept items and (1 - m) * x for stored ones: forward values unchanged, and
    # d loss / d m = +w x on kept items, -w x on stored ones (both paths of the gate).
    x = torch.tensor([[[1.0], [2.0], [3.0], [4.0], [5.0]]])
    w = torch.tensor([[[0.5], [-1.0], [2.0], [0.25], [3.0]]])
    routing = split(1, 5, [1, 3])
    hard = torch.zeros(1, 5).scatter(1, routing.keep, 1.0)
    soft = torch.full((1, 5), 0.3, requires_grad=True)
    routing.mask = hard + (soft - soft.detach())
    for buf in (StoreBuffer(), DropBuffer()):
        state = SparsityState()
        active = buf.split(Stream.dense(x), routing, torch.zeros(1, 5), state, "t")
        back = buf.restore(active.with_x(active.x + 1), state, "t")
        expected = x.clone()
        expected[:, [1, 3]] += 1
        assert torch.equal(back.x, expected)
        soft.grad = None
        (back.x * w).sum().backward()
        sign = torch.tensor([[-1.0, 1.0, -1.0, 1.0, -1.0]])
        assert torch.equal(soft.grad, sign * (w * x)[..., 0])


def test_store_buffer_reports_its_bytes():
    state = SparsityState()
    StoreBuffer().split(
        Stream.dense(torch.zeros(2, 10, 4)), split(2, 10, [0]), torch.zeros(2, 10), state, "q"
    )
    assert state.peak_buffer_bytes == 2 * 9 * 4 * 4


def test_drop_buffer_does_not_reactivate_but_restores_for_the_dense_layout():
    x = torch.randn(2, 8, 3)
    state = SparsityState()
    buf = DropBuffer()
    a = buf.split(Stream.dense(x), split(2, 8, [2, 3]), torch.zeros(2, 8), state, "t")
    assert buf.reactivate(a, state, "t").count == 2
    assert torch.equal(buf.restore(a, state, "t").x, x)


def test_merge_buffer_builds_score_weighted_representatives_and_unmerges_residuals():
    x = torch.tensor([[[1.0], [2.0], [4.0], [8.0]]])
    scores = torch.log(torch.tensor([[0.5, 0.1, 0.3, 0.1]]))
    routing = split(1, 4, [0])
    state = SparsityState()
    buf = MergeBuffer()
    active = buf.split(Stream.dense(x), routing, scores, state, "t")
    # rest = items 1, 2, 3 with probabilities 0.1, 0.3, 0.1 -> weights 0.2, 0.6, 0.2
    assert active.count == 2
    assert torch.allclose(active.x[0, 1], torch.tensor([0.2 * 2 + 0.6 * 4 + 0.2 * 8]))
    out = active.with_x(active.x + torch.tensor([[[10.0], [100.0]]]))
    back = buf.after_block(out, state, "t")
    assert back.index.tolist() == [[0, 1, 2, 3]]
    assert torch.allclose(back.x.squeeze(-1), torch.tensor([[11.0, 102.0, 104.0, 108.0]]))
    # It held the stream before the split (4 items) and one representative's input, float32.
    assert state.peak_buffer_bytes == (4 + 1) * 1 * 4


def test_merge_buffer_merges_per_group():
    x = torch.arange(6.0).reshape(1, 6, 1)
    mask = torch.tensor([[True, False, False, True, False, False]])
    keep, rest = split_by_keep_mask(mask)
    routing = Routing(keep=keep, rest=rest, groups=torch.tensor([[0, 0, 1, 1]]), num_groups=2)
    active = MergeBuffer().split(Stream.dense(x), routing, torch.zeros(1, 6), SparsityState(), "t")
    assert active.x.squeeze(-1).tolist() == [[0.0, 3.0, 1.5, 4.5]]
