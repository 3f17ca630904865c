import torch

from sparsekit.sparsity import SiteContext, SparsityState, Stream
from sparsekit.sparsity.scorers import KEEP, LocalGlobalScorer, PredictorLG, predictor_sites
from sparsekit.testing.conformance import SPEC


def test_predictor_gives_log_probabilities_per_token():
    torch.manual_seed(0)
    predictor = PredictorLG(16)
    out = predictor(torch.randn(3, 10, 16))
    assert out.shape == (3, 10, 2)
    assert torch.allclose(out.exp().sum(-1), torch.ones(3, 10), atol=1e-6)


def test_predictor_layers_follow_dynamicvit():
    predictor = PredictorLG(16)
    widths = [
        (m.in_features, m.out_features) for m in predictor.modules() if hasattr(m, "in_features")
    ]
    assert widths == [(16, 16), (16, 8), (8, 4), (4, 2)]


def test_predictor_equals_dynamicvits_concatenated_form():
    """`head(cat([local, mean(global)]))` as `PredictorLG` writes it, gradients included."""
    torch.manual_seed(0)
    predictor = PredictorLG(16)
    x = torch.randn(2, 5, 16, requires_grad=True)
    h = predictor.embed(x)
    context = h[..., 8:].mean(1, keepdim=True).expand(-1, 5, -1)
    want = predictor.head(torch.cat([h[..., :8], context], -1))
    got = predictor(x)
    assert torch.allclose(got, want, atol=1e-6)
    w = torch.randn_like(want)
    (g_want,) = torch.autograd.grad((want * w).sum(), x)
    (g_got,) = torch.autograd.grad((got * w).sum(), x)
    assert torch.allclose(g_got, g_want, atol=1e-6)


def test_global_half_reads_only_active_tokens():
    torch.manual_seed(0)
    predictor = PredictorLG(16)
    x = torch.randn(1, 6, 16)
    active = torch.tensor([[1.0, 1.0, 1.0, 0.0, 0.0, 0.0]])
    masked = predictor(x, active)
    # The inactive tokens may be anything: the active ones score the same.
    changed = x.clone()
    changed[:, 3:] = 100.0 * torch.randn(1, 3, 16)
    assert torch.allclose(predictor(changed, active)[:, :3], masked[:, :3], atol=1e-6)
    # And they score as if the inactive tokens were not in the image at all.
    assert torch.allclose(predictor(x[:, :3])[:, :3], masked[:, :3], atol=1e-6)


def test_global_half_is_shared_by_the_tokens_of_one_image_only():
    torch.manual_seed(0)
    predictor = PredictorLG(16)
    x = torch.randn(2, 5, 16)
    changed = x.clone()
    changed[1, 0] = torch.randn(16)  # another token of image 1
    out, out2 = predictor(x), predictor(changed)
    assert torch.equal(out[0], out2[0])
    assert (out[1, 1:] - out2[1, 1:]).abs().max() > 1e-6


def test_keep_log_prob_is_channel_keep():
    torch.manual_seed(0)
    predictor = PredictorLG(8)
    x = torch.randn(2, 4, 8)
    assert torch.equal(predictor.keep_log_prob(x), predictor(x)[..., KEEP])


def test_local_global_scorer_uses_the_predictor_of_its_site():
    torch.manual_seed(0)
    scorer = LocalGlobalScorer(SPEC.backbone_dim, [1, 3])
    stream = Stream.dense(torch.randn(2, 7, SPEC.backbone_dim))
    ctx = SiteContext(kind="backbone", layer=3, spec=SPEC)
    scores = scorer(stream, ctx, SparsityState())
    assert torch.equal(scores.score, scorer.predictors["3"].keep_log_prob(stream.x))
    assert not torch.equal(scores.score, scorer.predictors["1"].keep_log_prob(stream.x))


def test_predictor_sites_sit_at_quarters_of_the_depth():
    assert predictor_sites(12) == [3, 6, 9]
    assert predictor_sites(24) == [6, 12, 18]
    assert predictor_sites(6) == [1, 3, 4]
    assert predictor_sites(2) == [0, 1]
