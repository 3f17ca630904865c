"""Values that flow between the detector and a strategy: streams, scores, routings."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import torch
from torch import Tensor

# The token field by which a strategy weights tokens as attention keys (`Stream.fields`).
KEY_POLICY = "key_policy"
# The token field of a joint stream (`join_views`): the camera of each token, `[B, N]` int64.
VIEW = "view"


@dataclass
class Stream:
    """The active items at a site, and what is needed to put them back.

    Attributes:
        x: active items `[B, N, C]`. For tokens B is batch x views (one row per camera image),
            or the batch for a joint stream (`join_views`: one row per sample, all its views).
        index: original position of each active item in the dense layout, `[B, N]` (int64).
        total: number of items in the dense layout (tokens per image, or per sample for a
            joint stream, or queries).
        fields: per-item tensors that travel with `x`, each `[B, N, ...]`: grid positions
            `"pos"` `[B, N, 2]` (row, col) for tokens, reference points `"ref"` `[B, N, 3]` for
            queries, `KEY_POLICY` `[B, N]` for tokens whose attention weights keys by a soft
            keep policy (DynamicViT's masked training; the backbone passes it to every block),
            `VIEW` `[B, N]` for a joint stream's tokens, anything else a model needs gathered
            alongside.
    """

    x: Tensor
    index: Tensor
    total: int
    fields: dict[str, Tensor] = field(default_factory=dict)

    @classmethod
    def dense(cls, x: Tensor, fields: dict[str, Tensor] | None = None) -> Stream:
        """A stream holding every item of `x` `[B, N, C]` in order."""
        b, n = x.shape[:2]
        index = torch.arange(n, device=x.device).expand(b, n)
        return cls(x=x, index=index, total=n, fields=dict(fields or {}))

    @property
    def count(self) -> int:
        """Number of active items per row."""
        return self.x.shape[1]

    @property
    def keep_fraction(self) -> float:
        """Fraction of the dense layout that is active."""
        return self.count / self.total

    def gather(self, idx: Tensor) -> Stream:
        """The sub-stream at row-wise positions `idx` `[B, K]` (positions into this stream)."""
        return replace(
            self,
            x=gather_rows(self.x, idx),
            index=torch.gather(self.index, 1, idx),
            fields={k: gather_rows(v, idx) for k, v in self.fields.items()},
        )

    def with_x(self, x: Tensor) -> Stream:
        """The same items carrying new features `x` `[B, N, C']`."""
        return replace(self, x=x)

    def concat(self, other: Stream) -> Stream:
        """This stream followed by `other` (same rows, disjoint items)."""
        return replace(
            self,
            x=torch.cat([self.x, other.x], 1),
            index=torch.cat([self.index, other.index], 1),
            fields={k: torch.cat([v, other.fields[k]], 1) for k, v in self.fields.items()},
        )

    def sorted(self) -> Stream:
        """The same items in their original order."""
        order = torch.argsort(self.index, dim=1, stable=True)
        return self.gather(order)

    def scatter_dense(self, fill: Tensor | None = None) -> Tensor:
        """The dense layout `[B, total, C]`: active items in place, `fill` (or 0) elsewhere."""
        b, _, c = self.x.shape
        out = fill.clone() if fill is not None else self.x.new_zeros(b, self.total, c)
        return out.scatter(1, self.index.unsqueeze(-1).expand(-1, -1, c), self.x)


def join_views(stream: Stream, views: int) -> Stream:
    """One row per sample from one row per camera image: a sample's `views` rows side by side.

    A token at position `i` of view `v` gets position `v * total + i` in the sample's layout of
    `views * total` tokens, and the field `VIEW` holds `v`; a router then ranks the tokens of
    all views together (SToRe3D's `TopK` over a frame's tokens), so views may keep different
    counts. The backbone's attention still runs within each image (`TokenGeometry`).
    """
    if VIEW in stream.fields:
        return stream
    bv, n = stream.index.shape
    if bv % views:
        raise ValueError(f"a token stream of {bv} rows is not whole samples of {views} views")
    b = bv // views
    view = torch.arange(views, device=stream.index.device).repeat_interleave(n).expand(b, -1)
    fields = {k: v.reshape(b, views * n, *v.shape[2:]) for k, v in stream.fields.items()}
    fields[VIEW] = view
    offset = (view * stream.total).view(b, views, n)
    return Stream(
        x=stream.x.reshape(b, views * n, *stream.x.shape[2:]),
        index=(stream.index.view(b, views, n) + offset).view(b, views * n),
        total=views * stream.total,
        fields=fields,
    )


def split_views(stream: Stream, views: int) -> Stream:
    """The inverse of `join_views` for a stream in which every view holds the same count (such
    as the complete layout a buffer restores): one row per camera image again, in the order
    the joint stream held them."""
    if VIEW not in stream.fields:
        return stream
    b, n = stream.index.shape
    view = stream.fields[VIEW]
    counts = torch.bincount(_image_ids(view, views), minlength=b * views)
    if n % views or not bool((counts == n // views).all()):
        raise ValueError(
            f"a joint token stream splits into images only where every view holds the same "
            f"count; its views hold {counts.view(b, views).tolist()}"
        )
    order = torch.argsort(view, dim=1, stable=True)
    in_order = bool((order == torch.arange(n, device=order.device)).all())
    joint = stream if in_order else stream.gather(order)
    per_image = stream.total // views
    fields = {
        k: v.reshape(b * views, n // views, *v.shape[2:])
        for k, v in joint.fields.items()
        if k != VIEW
    }
    local = joint.index - joint.fields[VIEW] * per_image
    return Stream(
        x=joint.x.reshape(b * views, n // views, *joint.x.shape[2:]),
        index=local.reshape(b * views, n // views),
        total=per_image,
        fields=fields,
    )


def view_rows(index: Tensor, view: Tensor, total: int, views: int) -> Tensor:
    """A joint stream's original positions `index` `[B, N]` (of tokens in cameras `view`) as
    one row per camera image `[B * views, M]`, each image's positions (into its own layout of
    `total` tokens) first, in stream order, then -1 to the widest image's count M."""
    b = index.shape[0]
    flat = _image_ids(view, views)
    counts, order, slot = group_ranks(flat, b * views)
    width = int(counts.max()) if counts.numel() else 0
    out = index.new_full((b * views, width), -1)
    local = (index - view * total).flatten()[order]
    out[flat[order], slot] = local
    return out


def _image_ids(view: Tensor, views: int) -> Tensor:
    """The camera image (`sample * views + view`) of each token of a joint stream, flat."""
    return (view + views * torch.arange(view.shape[0], device=view.device)[:, None]).flatten()


def group_ranks(ids: Tensor, groups: int) -> tuple[Tensor, Tensor, Tensor]:
    """Items `[M]` in groups `ids` (each in `0 .. groups - 1`): the count of each group
    `[groups]`, the stable order that sorts the items by group `[M]`, and the rank of each
    sorted item within its group `[M]` (its slot, in the items' own order)."""
    counts = torch.bincount(ids, minlength=groups)
    order = torch.argsort(ids, stable=True)
    starts = torch.cumsum(counts, 0) - counts
    rank = torch.arange(ids.numel(), device=ids.device) - starts[ids[order]]
    return counts, order, rank


def gather_rows(t: Tensor, idx: Tensor) -> Tensor:
    """`t[b, idx[b, k], ...]` for a tensor `[B, N, ...]` and indices `[B, K]`."""
    shape = idx.shape + t.shape[2:]
    expanded = idx.reshape(*idx.shape, *([1] * (t.dim() - 2))).expand(shape)
    return torch.gather(t, 1, expanded)


@dataclass
class Scores:
    """A scorer's verdict: relevance per active item `[B, N]` (higher keeps), and its losses."""

    score: Tensor
    losses: dict[str, Tensor] = field(default_factory=dict)


@dataclass
class Routing:
    """A router's split of a stream.

    Attributes:
        keep: positions (into the stream) of the items that stay active, `[B, K]`, ascending.
        rest: positions of the other items, `[B, N - K]`, ascending.
        mask: in training, a differentiable keep mask `[B, N]` whose forward value is the hard
            0/1 decision (straight-through); None where routing is not differentiable.
        groups: for merge buffers, the group (e.g. window) of each rest item `[B, N - K]` and
            the number of groups; None when the rest forms one group per row.
    """

    keep: Tensor
    rest: Tensor
    mask: Tensor | None = None
    groups: Tensor | None = None
    num_groups: int = 1
