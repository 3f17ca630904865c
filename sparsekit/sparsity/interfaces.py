"""The small interfaces a strategy is built from. Each has one job and one or two methods."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

from torch import Tensor

from sparsekit.sparsity.site import SiteContext, SparsityState
from sparsekit.sparsity.stream import Routing, Scores, Stream


@runtime_checkable
class Scorer(Protocol):
    """Gives each active item a relevance score; higher means keep. Usually an `nn.Module`.

    Scores are read as logits (or log-probabilities): Gumbel routing perturbs them, and merge
    buffers weight items by their softmax.
    """

    def __call__(self, stream: Stream, ctx: SiteContext, state: SparsityState) -> Scores: ...


@runtime_checkable
class Router(Protocol):
    """Turns scores `[B, N]` and a keep count into a split of the stream."""

    def route(self, scores: Tensor, keep: int, stream: Stream, ctx: SiteContext) -> Routing: ...


@runtime_checkable
class Buffer(Protocol):
    """What happens to the items a router did not keep.

    `split` returns the active stream and stashes the rest in `state` under `key`;
    `after_block` runs after the block at the same site (merge buffers unmerge there);
    `reactivate` brings stashed items back into the active stream at a later site;
    `restore` returns the complete stream (every original item, in order) for the dense layout.
    """

    def split(
        self, stream: Stream, routing: Routing, scores: Tensor, state: SparsityState, key: str
    ) -> Stream: ...

    def after_block(self, stream: Stream, state: SparsityState, key: str) -> Stream: ...

    def reactivate(self, stream: Stream, state: SparsityState, key: str) -> Stream: ...

    def restore(self, stream: Stream, state: SparsityState, key: str) -> Stream: ...


@runtime_checkable
class Schedule(Protocol):
    """Target keep ratio per site layer: the fraction of the dense layout processed there."""

    def ratios(self) -> dict[int, float]: ...
