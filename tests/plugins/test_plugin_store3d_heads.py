"""SToRe3D's relevance heads: what they read, and token relevance as mean query attention."""

from __future__ import annotations

import math

import torch
from sparsekit_plugins.store3d.heads import (
    PRIOR_FLOOR,
    QueryRelevanceHead,
    batch_cameras,
    ego_motion,
)
from sparsekit_plugins.store3d.scorers import EgoTerm, QueryScorer, TokenScorer

from sparsekit.sparsity import DetectorSpec, SiteContext, SparsityState, Stream
from sparsekit.testing.conformance import synthetic_batch

SPEC = DetectorSpec(
    backbone_layers=4,
    backbone_dim=8,
    global_layers=(1, 3),
    window=2,
    grid=(3, 4),
    views=2,
    decoder_layers=3,
    decoder_dim=6,
    num_queries=10,
)


def test_query_head_reads_query_and_context():
    torch.manual_seed(0)
    head = QueryRelevanceHead(dim=6, hidden=12)
    assert head.mlp[0].in_features == 12  # [q || c]
    q, c = torch.randn(2, 5, 6), torch.randn(2, 5, 6)
    logits = head(q, c)
    assert logits.shape == (2, 5)
    assert not torch.allclose(head(q, c + 1.0), logits)
    assert not torch.allclose(head(q + 1.0, c), logits)
    # The head is exactly u^T GELU(W [q || c] + b) + b_u.
    lin1, _, lin2 = head.mlp
    want = lin2(torch.nn.functional.gelu(lin1(torch.cat([q, c], -1)))).squeeze(-1)
    assert torch.allclose(logits, want)


def test_query_head_scores_in_float32_under_a_bfloat16_autocast():
    """The paper recipes train under bf16 autocast; there the head's logits came out bfloat16,
    whose 8-bit mantissa tied near neighbours, and the top-K queries are a top-k of them."""
    torch.manual_seed(0)
    head = QueryRelevanceHead(dim=6, hidden=12)
    q, c = torch.randn(1, 200, 6), torch.randn(1, 200, 6)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        logits = head(q, c)
    assert logits.dtype == torch.float32
    assert torch.equal(logits, head(q, c))  # what the float32 head gives outside autocast
    assert len(set(logits.flatten().tolist())) == 200


def test_plan_head_also_reads_the_ego_embedding():
    torch.manual_seed(0)
    head = QueryRelevanceHead(dim=6, hidden=12, ego_dim=4)
    assert head.mlp[0].in_features == 16  # [q || c || e_t]
    q, c = torch.randn(2, 5, 6), torch.randn(2, 5, 6)
    e = torch.randn(2, 4)
    logits = head(q, c, e)
    assert logits.shape == (2, 5)
    moved = e.clone()
    moved[1] += 1.0
    changed = head(q, c, moved)
    assert torch.equal(changed[0], logits[0]) and not torch.allclose(changed[1], logits[1])


def test_heads_stop_gradients_into_queries_and_contexts():
    head = QueryRelevanceHead(dim=6, hidden=12)
    q = torch.randn(1, 4, 6, requires_grad=True)
    c = torch.randn(1, 4, 6, requires_grad=True)
    head(q, c).sum().backward()
    assert q.grad is None and c.grad is None
    assert head.mlp[0].weight.grad is not None


def test_ego_motion_from_the_previous_pose():
    yaw = 0.1
    prev = torch.eye(4, dtype=torch.float64)
    now = torch.eye(4, dtype=torch.float64)
    now[:3, :3] = torch.tensor(
        [[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]]
    )
    now[:2, 3] = torch.tensor([5.0, 0.0])  # 5 m along global x in 0.5 s
    batch = {
        "ego_pose": now[None],
        "prev_ego_pose": prev[None],
        "timestamp": torch.tensor([10.5], dtype=torch.float64),
        "prev_timestamp": torch.tensor([10.0], dtype=torch.float64),
    }
    motion = ego_motion(batch, 1, torch.device("cpu"))[0]
    # 10 m/s along global x, seen from the turned ego frame; turning at 0.2 rad/s.
    want = torch.tensor([10 * math.cos(yaw), -10 * math.sin(yaw), 0.2])
    assert torch.allclose(motion, want.float(), atol=1e-5)


def test_ego_motion_is_at_rest_on_the_first_frame():
    pose = torch.eye(4, dtype=torch.float64)[None]
    t = torch.tensor([3.0], dtype=torch.float64)
    batch = {"ego_pose": pose, "prev_ego_pose": pose, "timestamp": t, "prev_timestamp": t}
    assert torch.equal(ego_motion(batch, 1, torch.device("cpu")), torch.zeros(1, 3))


def _brute_force_projection(ref, intr, extr, image_size, grid, r, c, sigma):
    """The prior of one query (metric point) for one token, by the pinhole formula."""
    cam = extr[:3, :3] @ ref + extr[:3, 3]
    pix = intr @ cam
    depth = float(pix[2])
    if depth <= 0.1:
        return PRIOR_FLOOR
    u, v = float(pix[0]) / depth, float(pix[1]) / depth
    h, w = image_size
    # Pixel centres at integer coordinates: the image spans [-0.5, W - 0.5] x [-0.5, H - 0.5].
    if not (-0.5 <= u <= w - 0.5 and -0.5 <= v <= h - 0.5):
        return PRIOR_FLOOR
    col, row = (u + 0.5) / w * grid[1] - 0.5, (v + 0.5) / h * grid[0] - 0.5
    return -((row - r) ** 2 + (col - c) ** 2) / (2 * sigma**2)


def _token_setup(thinned: bool):
    g = torch.Generator().manual_seed(0)
    b, v, n = 2, SPEC.views, SPEC.grid[0] * SPEC.grid[1]
    tokens = torch.randn(b * v, n, SPEC.backbone_dim, generator=g)
    rows, cols = torch.meshgrid(torch.arange(3), torch.arange(4), indexing="ij")
    pos = torch.stack([rows, cols], -1).view(1, n, 2).expand(b * v, n, 2)
    stream = Stream.dense(tokens, {"pos": pos})
    if thinned:  # a later site: each image keeps 7 of its 12 tokens, in scrambled order
        keep = torch.stack([torch.randperm(n, generator=g)[:7] for _ in range(b * v)])
        stream = stream.gather(keep)
    # Queries ahead of camera 0 (looking along +x) and beside the ego (camera 1 sees them).
    ref = torch.cat(
        [torch.rand(b, 10, 1, generator=g) * 10 + 5, torch.randn(b, 10, 2, generator=g)], -1
    )
    ref[:, 5:, 0] *= -1
    queries = Stream.dense(torch.randn(b, 10, SPEC.decoder_dim, generator=g), {"ref": ref})
    batch = synthetic_batch(SPEC, b, seed=0)
    ctx = SiteContext(kind="backbone", layer=1, spec=SPEC, batch=batch, queries=queries)
    return stream, ctx


def test_token_relevance_is_the_mean_attention_of_the_top_k_queries():
    for thinned in (False, True):
        torch.manual_seed(0)
        scorer = TokenScorer([1], 8, 6, hidden=12, attn_dim=5, sigma=1.5, top=4, ego=EgoTerm(0))
        stream, ctx = _token_setup(thinned)
        state = SparsityState()
        score = scorer(stream, ctx, state).score  # [B * V, N]
        assert score.shape == stream.x.shape[:2]

        q = ctx.queries
        rel = scorer.query_head(q.x, torch.zeros_like(q.x))
        attn = scorer.relevance["1"]
        cams = batch_cameras(ctx.batch, SPEC.views)
        b, v, n = 2, SPEC.views, stream.count
        want = torch.zeros(b * v, n)
        for s in range(b):
            top = torch.argsort(rel[s], descending=True)[:4].tolist()
            for j in top:
                logits = torch.zeros(v, n)
                for view in range(v):
                    row = s * v + view
                    for i in range(n):
                        r, c = stream.fields["pos"][row, i].tolist()
                        content = attn.q_proj(q.x[s, j]) @ attn.k_proj(stream.x[row, i])
                        prior = _brute_force_projection(
                            q.fields["ref"][s, j], cams.intrinsics[s, view],
                            cams.extrinsics[s, view], cams.image_size, SPEC.grid, r, c, 1.5,
                        )  # fmt: skip
                        logits[view, i] = content / math.sqrt(5) + prior
                want[s * v : (s + 1) * v] += logits.flatten().softmax(0).view(v, n) / 4
        assert torch.allclose(score.exp(), want, atol=1e-6, rtol=1e-4), f"thinned={thinned}"
        # One prediction (the backbone query head's) is kept for the relevance loss.
        assert len(state.stash["store3d.relevance"]) == 1


def test_token_relevance_is_computed_in_float32_under_a_bfloat16_autocast():
    """Before: its content logits came out bfloat16 and its geometric prior, projected in
    bfloat16, a few nats off near the peak (and on a GPU the in-place sum of the two dtypes
    raised). Now the scores are those of the float32 pass."""
    torch.manual_seed(0)
    scorer = TokenScorer([1], 8, 6, hidden=12, attn_dim=5, sigma=1.5, top=4, ego=EgoTerm(0))
    stream, ctx = _token_setup(True)
    want = scorer(stream, ctx, SparsityState()).score
    with torch.autocast("cpu", dtype=torch.bfloat16):
        got = scorer(stream, ctx, SparsityState()).score
    assert got.dtype == torch.float32 and torch.equal(got, want)


def test_token_relevance_sums_to_one_per_sample_across_views():
    torch.manual_seed(0)
    scorer = TokenScorer([1], 8, 6, hidden=12, attn_dim=5, sigma=1.5, top=4, ego=EgoTerm(0))
    stream, ctx = _token_setup(thinned=False)
    score = scorer(stream, ctx, SparsityState()).score
    per_sample = score.exp().view(2, -1).sum(1)
    assert torch.allclose(per_sample, torch.ones(2), atol=1e-6)


def test_token_scorer_scores_the_queries_once_per_pass():
    torch.manual_seed(0)
    scorer = TokenScorer([1, 2], 8, 6, hidden=12, attn_dim=5, sigma=1.5, top=4, ego=EgoTerm(0))
    stream, ctx = _token_setup(thinned=False)
    state = SparsityState()
    scorer(stream, ctx, state)
    ctx.layer = 2
    scorer(stream, ctx, state)
    assert len(state.stash["store3d.relevance"]) == 1


def test_query_scorer_reads_the_decoder_context_field():
    torch.manual_seed(0)
    scorer = QueryScorer([1], dim=6, hidden=12, ego=EgoTerm(0))
    x = torch.randn(1, 5, 6)
    ctx = SiteContext(kind="decoder", layer=1, spec=SPEC)
    plain = scorer(Stream.dense(x, {"ref": torch.zeros(1, 5, 3)}), ctx, SparsityState()).score
    stream = Stream.dense(x, {"ref": torch.zeros(1, 5, 3), "context": torch.randn(1, 5, 6)})
    with_context = scorer(stream, ctx, SparsityState()).score
    assert not torch.allclose(plain, with_context)
    head = scorer.heads["1"]
    assert torch.allclose(with_context, head(x, stream.fields["context"]))
