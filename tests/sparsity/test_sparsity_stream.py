import torch

from sparsekit.sparsity import Stream
from sparsekit.sparsity.stream import gather_rows


def test_dense_stream_indexes_every_item_in_order():
    s = Stream.dense(torch.zeros(2, 5, 3))
    assert s.total == 5 and s.count == 5
    assert torch.equal(s.index, torch.arange(5).expand(2, 5))


def test_gather_takes_items_and_fields_per_row():
    x = torch.arange(2 * 4 * 1.0).reshape(2, 4, 1)
    s = Stream.dense(x, {"pos": torch.arange(8).reshape(2, 4, 1)})
    sub = s.gather(torch.tensor([[3, 0], [1, 2]]))
    assert sub.x.squeeze(-1).tolist() == [[3.0, 0.0], [5.0, 6.0]]
    assert sub.index.tolist() == [[3, 0], [1, 2]]
    assert sub.fields["pos"].squeeze(-1).tolist() == [[3, 0], [5, 6]]
    assert sub.total == 4


def test_scatter_dense_fills_missing_positions():
    s = Stream.dense(torch.ones(1, 4, 2)).gather(torch.tensor([[1, 3]]))
    dense = s.scatter_dense()
    assert dense[0, :, 0].tolist() == [0.0, 1.0, 0.0, 1.0]


def test_sorted_restores_original_order_after_concat():
    s = Stream.dense(torch.randn(2, 6, 3))
    a, b = (
        s.gather(torch.tensor([[4, 1], [0, 5]])),
        s.gather(torch.tensor([[0, 2, 3, 5], [1, 2, 3, 4]])),
    )
    back = a.concat(b).sorted()
    assert torch.equal(back.x, s.x) and torch.equal(back.index, s.index)


def test_gather_rows_handles_trailing_dimensions():
    t = torch.arange(24).reshape(1, 4, 3, 2)
    out = gather_rows(t, torch.tensor([[2]]))
    assert torch.equal(out[0, 0], t[0, 2])
