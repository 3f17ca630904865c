"""Values that flow between the detector and a strategy: streams, scores, routings."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import torch
from torch import Tensor

# The token field by which a strategy weights tokens as attention keys (`Stream.fields`).
KEY_POLICY = "key_policy"


@dataclass
class Stream:
    """The active items at a site, and what is needed to put them back.

    Attributes:
        x: active items `[B, N, C]`. For tokens B is batch x views (one row per camera image).
        index: original position of each active item in the dense layout, `[B, N]` (int64).
        total: number of items in the dense layout (tokens per image, or queries).
        fields: per-item tensors that travel with `x`, each `[B, N, ...]`: grid positions
            `"pos"` `[B, N, 2]` (row, col) for tokens, reference points `"ref"` `[B, N, 3]` for
            queries, `KEY_POLICY` `[B, N]` for tokens whose attention weights keys by a soft
            keep policy (DynamicViT's masked training; the backbone passes it to every block),
            anything else a model needs gathered alongside.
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
