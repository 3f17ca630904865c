import torch

from sparsekit.sparsity import (
    DetectorSpec,
    GumbelTopKRouter,
    RandomRouter,
    SiteContext,
    Stream,
    TopKRouter,
    WindowTopKRouter,
)

SPEC = DetectorSpec(6, 8, (1, 3, 5), 2, (4, 4), 1, 3, 8, 10)


def ctx(training=False, seed=0):
    return SiteContext(
        "backbone", 1, SPEC, training=training, generator=torch.Generator().manual_seed(seed)
    )


def grid_stream(b=2):
    pos = torch.stack(torch.meshgrid(torch.arange(4), torch.arange(4), indexing="ij"), -1)
    return Stream.dense(torch.randn(b, 16, 8), {"pos": pos.reshape(1, 16, 2).expand(b, 16, 2)})


def test_top_k_keeps_the_highest_scores_in_ascending_order():
    scores = torch.tensor([[0.1, 0.9, 0.5, 0.7, 0.2]])
    r = TopKRouter().route(scores, 3, Stream.dense(torch.zeros(1, 5, 1)), ctx())
    assert r.keep.tolist() == [[1, 2, 3]]
    assert r.rest.tolist() == [[0, 4]]
    assert r.mask is None


def test_gumbel_top_k_keeps_exactly_k_and_passes_gradients():
    scores = torch.randn(3, 20, requires_grad=True)
    r = GumbelTopKRouter(tau=0.5).route(scores, 7, Stream.dense(torch.zeros(3, 20, 1)), ctx(True))
    assert r.keep.shape == (3, 7) and r.rest.shape == (3, 13)
    hard = torch.zeros(3, 20).scatter(1, r.keep, 1.0)
    assert torch.equal(r.mask.detach(), hard)  # the forward value is the hard decision
    (r.mask * torch.arange(20.0)).sum().backward()
    assert scores.grad is not None and scores.grad.abs().sum() > 0


def test_gumbel_top_k_at_inference_is_plain_top_k():
    scores = torch.randn(2, 10)
    r = GumbelTopKRouter().route(scores, 4, Stream.dense(torch.zeros(2, 10, 1)), ctx(False))
    assert torch.equal(r.keep, torch.sort(torch.topk(scores, 4).indices, 1).values)


def test_random_router_is_seeded_and_ignores_scores():
    s = Stream.dense(torch.zeros(2, 30, 1))
    a = RandomRouter().route(torch.zeros(2, 30), 10, s, ctx(seed=5))
    b = RandomRouter().route(torch.randn(2, 30), 10, s, ctx(seed=5))
    c = RandomRouter().route(torch.zeros(2, 30), 10, s, ctx(seed=6))
    assert torch.equal(a.keep, b.keep) and not torch.equal(a.keep, c.keep)


def test_window_top_k_keeps_an_equal_count_in_every_window():
    stream = grid_stream()
    scores = torch.randn(2, 16)
    r = WindowTopKRouter(window=2).route(scores, 8, stream, ctx())
    pos = stream.fields["pos"][0]
    window = (pos[:, 0] // 2) * 2 + pos[:, 1] // 2
    for row in range(2):
        kept_windows = window[r.keep[row]]
        assert torch.bincount(kept_windows, minlength=4).tolist() == [2, 2, 2, 2]
        # the kept ones are each window's best
        for w in range(4):
            members = (window == w).nonzero().squeeze(1)
            best = members[torch.topk(scores[row, members], 2).indices]
            assert set(best.tolist()) == set(r.keep[row][kept_windows == w].tolist())
    assert torch.equal(r.groups, window[r.rest])
    assert r.num_groups == 4


def test_random_draws_come_from_the_generators_device_whatever_the_streams(monkeypatch):
    """torch draws a CUDA tensor only from a CUDA generator, and the run's generator is a CPU
    one (a checkpoint keeps its state): the routers' noise is drawn on the generator's device
    and moved, so a GPU pass draws the numbers a CPU pass draws. Here torch is held to that
    rule, and the stream's scores live on the meta device."""
    from sparsekit.sparsity.routers import gumbel_noise, uniform

    real = torch.rand

    def strict_rand(*shape, generator=None, device=None, **kw):
        on = torch.device(device or "cpu")
        if generator is not None and on != generator.device:
            raise RuntimeError(f"Expected a '{on.type}' device type for generator")
        return real(*shape, generator=generator, device=device, **kw)

    monkeypatch.setattr(torch, "rand", strict_rand)
    meta = torch.empty(2, 5, device="meta")
    assert gumbel_noise(meta, torch.Generator().manual_seed(0)).device.type == "meta"
    drawn = uniform((2, 5), torch.Generator().manual_seed(3), torch.device("meta"))
    assert drawn.device.type == "meta"
    drawn = uniform((2, 5), torch.Generator().manual_seed(3), torch.device("cpu"))
    assert torch.equal(drawn, real(2, 5, generator=torch.Generator().manual_seed(3)))
