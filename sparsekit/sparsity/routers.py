"""Routers: scores and a keep count in, a split out."""

from __future__ import annotations

import torch
from torch import Tensor

from sparsekit.sparsity.site import DetectorSpec, SiteContext
from sparsekit.sparsity.stream import Routing, Stream


def split_by_keep_mask(keep_mask: Tensor) -> tuple[Tensor, Tensor]:
    """Ascending positions of True and of False items in a boolean mask `[B, N]`.

    Every row must hold the same number of True items.
    """
    counts = keep_mask.sum(1)
    if not bool((counts == counts[0]).all()):
        raise ValueError(
            f"rows keep different counts {counts.tolist()}; a stream must stay rectangular"
        )
    k = int(counts[0])
    # A stable sort on the negated mask lists kept positions first, each group ascending.
    order = torch.argsort((~keep_mask).to(torch.int8), dim=1, stable=True)
    return order[:, :k], order[:, k:]


def top_k_split(scores: Tensor, keep: int) -> tuple[Tensor, Tensor]:
    """Positions of the `keep` highest scores and of the rest, each ascending."""
    top = torch.topk(scores, keep, dim=1, sorted=False).indices
    keep_mask = torch.zeros_like(scores, dtype=torch.bool).scatter(1, top, True)
    return split_by_keep_mask(keep_mask)


class TopKRouter:
    """Keeps the `keep` highest-scoring items of each row."""

    def count_tolerance(self, spec: DetectorSpec) -> int:
        """How far (in items per row) the kept count may fall from the scheduled count."""
        return 1

    def route(self, scores: Tensor, keep: int, stream: Stream, ctx: SiteContext) -> Routing:
        kept, rest = top_k_split(scores, keep)
        return Routing(keep=kept, rest=rest)


def uniform(
    shape: tuple[int, ...] | torch.Size, generator: torch.Generator | None, device: torch.device
) -> Tensor:
    """Uniform samples in [0, 1) on `device`, drawn from `generator` on the generator's own
    device: the run's generator is a CPU one (its state is what a checkpoint keeps), which
    torch cannot draw CUDA tensors from, and a GPU run then draws the numbers a CPU run does."""
    source = generator.device if generator is not None else device
    return torch.rand(shape, generator=generator, device=source).to(device)


def gumbel_noise(like: Tensor, generator: torch.Generator | None) -> Tensor:
    """Standard Gumbel samples shaped and typed like `like`, drawn from `generator`."""
    u = uniform(like.shape, generator, like.device)
    return (-torch.log(-torch.log(u.clamp(1e-10, 1.0 - 1e-7)))).to(like.dtype)


# Gumbel temperatures a recipe may set: below, `scores / tau` overflows (a softmax of infinities
# is NaN, DynamicViT's relaxation); above, the relaxation is flat and passes no gradient.
TAU_RANGE = (1e-3, 1e3)


def check_tau(tau: float) -> None:
    """Refuse a Gumbel temperature outside `TAU_RANGE` (ValueError naming the `tau` key)."""
    lo, hi = TAU_RANGE
    if not lo <= tau <= hi:
        raise ValueError(f"tau: {tau!r} is outside [{lo:g}, {hi:g}]; use e.g. 1.0")


class GumbelTopKRouter(TopKRouter):
    """Top-k on Gumbel-perturbed scores in training, with a straight-through keep mask.

    The forward value of the mask is the hard 0/1 decision; its gradient is that of a soft
    relaxation `sigmoid((s + g - t) / tau)`, with `t` midway between the k-th and (k+1)-th
    perturbed scores. The buffers scale kept items by the mask and set-aside items by
    `1 - mask` (`sparsekit.sparsity.buffers`), so every score gets a gradient. At inference
    this is plain top-k.

    Args:
        tau: temperature of the relaxation.
    """

    def __init__(self, tau: float = 1.0) -> None:
        self.tau = tau

    def route(self, scores: Tensor, keep: int, stream: Stream, ctx: SiteContext) -> Routing:
        if not ctx.training:
            return TopKRouter().route(scores, keep, stream, ctx)
        perturbed = scores + gumbel_noise(scores, ctx.generator)
        top = torch.topk(perturbed.detach(), min(keep + 1, scores.shape[1]), dim=1).values
        kth = top[:, keep - 1 : keep]
        threshold = (kth + top[:, keep : keep + 1]) / 2 if keep < scores.shape[1] else kth - 1
        soft = torch.sigmoid((perturbed - threshold) / self.tau)
        kept, rest = top_k_split(perturbed.detach(), keep)
        hard = torch.zeros_like(soft).scatter(1, kept, 1.0)
        # `hard + (soft - soft.detach())` is exactly the hard mask in the forward pass.
        return Routing(keep=kept, rest=rest, mask=hard + (soft - soft.detach()))


class RandomRouter(TopKRouter):
    """Keeps `keep` items of each row chosen uniformly at random (ignores the scores)."""

    def route(self, scores: Tensor, keep: int, stream: Stream, ctx: SiteContext) -> Routing:
        noise = uniform(scores.shape, ctx.generator, scores.device)
        kept, rest = top_k_split(noise, keep)
        return Routing(keep=kept, rest=rest)


def window_ids(pos: Tensor, grid: tuple[int, int], window: int) -> tuple[Tensor, int]:
    """Window of each token from its grid position `pos` `[B, N, 2]`: ids `[B, N]` and the count.

    Windows tile the grid from the top-left; the last row and column of windows may be partial.
    """
    cols = -(-grid[1] // window)
    rows = -(-grid[0] // window)
    ids = (pos[..., 0].long() // window) * cols + pos[..., 1].long() // window
    return ids, rows * cols


class WindowTopKRouter(TopKRouter):
    """Keeps the same fraction inside every window, so each window stays a rectangle of tokens.

    Each window keeps `floor(size * keep / N)` of its tokens (at least one), the ones with the
    highest scores; the rest carry their window id in `Routing.groups` for merge buffers.
    The keep count per row is therefore the scheduled count to within rounding per window.

    Args:
        window: window size in tokens; None takes the detector's window.
    """

    def __init__(self, window: int | None = None) -> None:
        self.window = window

    def count_tolerance(self, spec: DetectorSpec) -> int:
        """Rounding happens per window: up to one item per window."""
        window = self.window or spec.window
        return max(1, window_ids(torch.zeros(1, 1, 2), spec.grid, window)[1])

    def route(self, scores: Tensor, keep: int, stream: Stream, ctx: SiteContext) -> Routing:
        window = self.window or ctx.spec.window
        ids, num = window_ids(stream.fields["pos"], ctx.spec.grid, window)
        sizes = torch.zeros(ids.shape[0], num, dtype=torch.long, device=ids.device)
        sizes.scatter_add_(1, ids, torch.ones_like(ids))
        quota = torch.where(sizes > 0, (sizes * keep // stream.count).clamp(min=1), sizes)
        # Rank inside the window: sort by score, then stably by window id.
        by_score = torch.argsort(scores.detach(), dim=1, descending=True, stable=True)
        by_window = torch.argsort(torch.gather(ids, 1, by_score), dim=1, stable=True)
        order = torch.gather(by_score, 1, by_window)
        sorted_ids = torch.gather(ids, 1, order)
        starts = torch.cumsum(sizes, 1) - sizes
        rank = torch.arange(ids.shape[1], device=ids.device) - torch.gather(starts, 1, sorted_ids)
        keep_sorted = rank < torch.gather(quota, 1, sorted_ids)
        keep_mask = torch.zeros_like(keep_sorted).scatter(1, order, keep_sorted)
        kept, rest = split_by_keep_mask(keep_mask)
        return Routing(keep=kept, rest=rest, groups=torch.gather(ids, 1, rest), num_groups=num)
