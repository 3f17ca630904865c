"""Buffers: what happens to the items a router did not keep, and how the dense layout returns."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from sparsekit.sparsity.site import SparsityState
from sparsekit.sparsity.stream import Routing, Stream, gather_rows


def kept_stream(stream: Stream, routing: Routing) -> Stream:
    """The kept items; in training their features are scaled by the straight-through mask."""
    kept = stream.gather(routing.keep)
    if routing.mask is not None:
        kept = kept.with_x(kept.x * gather_rows(routing.mask, routing.keep).unsqueeze(-1))
    return kept


def stash_bytes(state: SparsityState) -> int:
    """Bytes of features currently held in the pass's buffers."""
    total = 0
    for entries in state.stash.values():
        if isinstance(entries, list):
            total += sum(s.x.numel() * s.x.element_size() for s in entries if isinstance(s, Stream))
    return total


class _StashBuffer:
    """Keeps the rest items aside, as they were when they left the active stream."""

    def split(
        self, stream: Stream, routing: Routing, scores: Tensor, state: SparsityState, key: str
    ) -> Stream:
        state.stash.setdefault(key, []).append(stream.gather(routing.rest))
        state.peak_buffer_bytes = max(state.peak_buffer_bytes, stash_bytes(state))
        return kept_stream(stream, routing)

    def after_block(self, stream: Stream, state: SparsityState, key: str) -> Stream:
        return stream

    def restore(self, stream: Stream, state: SparsityState, key: str) -> Stream:
        """Every item back in original order: active ones with their latest features."""
        for stored in state.stash.pop(key, []):
            stream = stream.concat(stored)
        return stream.sorted()


class StoreBuffer(_StashBuffer):
    """Stores the rest and reactivates it at a later site (SToRe3D's store-reactivate)."""

    def reactivate(self, stream: Stream, state: SparsityState, key: str) -> Stream:
        return self.restore(stream, state, key)


class DropBuffer(_StashBuffer):
    """Removes the rest from computation for good (hard pruning).

    The dense layout at the end is filled with each dropped item's features from the moment
    it was dropped, so a feature pyramid still sees every position.
    """

    def reactivate(self, stream: Stream, state: SparsityState, key: str) -> Stream:
        return stream


@dataclass
class _Merged:
    source: Stream
    routing: Routing
    groups: Tensor
    rep_in: Tensor


class MergeBuffer:
    """Merges the rest of each group into one score-weighted representative; unmerges after.

    The representatives (one per group, e.g. per window) are appended to the kept items and go
    through the block; afterwards each merged item receives its representative's residual
    (output minus input) and the stream is the one before the split again, with new features
    (ToC3D / ToMe-style unmerge). Weights are the softmax of the scores within each group,
    i.e. probabilities when scores are log-probabilities. Groups without a merged item in any
    row get no representative.
    """

    def split(
        self, stream: Stream, routing: Routing, scores: Tensor, state: SparsityState, key: str
    ) -> Stream:
        rest = stream.gather(routing.rest)
        b = rest.x.shape[0]
        groups = routing.groups if routing.groups is not None else torch.zeros_like(routing.rest)
        g = routing.num_groups
        # Only groups that merge something somewhere: an empty window's representative would
        # be a zero token attending (and attended to) for nothing.
        present = torch.zeros(g, dtype=torch.bool, device=groups.device)
        present[groups.flatten()] = True
        groups = (torch.cumsum(present, 0) - 1)[groups]
        g = int(present.sum())
        logits = torch.gather(scores, 1, routing.rest).float()
        # Softmax within each group: subtract the group's max for stability.
        gmax = torch.full((b, g), -torch.inf, device=logits.device).scatter_reduce(
            1, groups, logits.detach(), "amax"
        )
        w = torch.exp(logits - torch.gather(gmax, 1, groups))
        wsum = torch.zeros(b, g, device=w.device).scatter_add(1, groups, w)
        w = (w / torch.gather(wsum, 1, groups)).to(rest.x.dtype)
        rep_x = _group_sum(rest.x * w.unsqueeze(-1), groups, g)
        fields = {}
        for name, value in rest.fields.items():
            summed = _group_sum(
                value.to(w.dtype) * w.view(b, -1, *[1] * (value.dim() - 2)), groups, g
            )
            fields[name] = (
                summed.round().to(value.dtype) if not value.is_floating_point() else summed
            )
        # Representatives sit outside the dense layout: their indices start at `total`.
        rep_index = stream.total + torch.arange(g, device=scores.device).expand(b, g)
        reps = Stream(x=rep_x, index=rep_index, total=stream.total, fields=fields)
        state.stash[key] = _Merged(source=stream, routing=routing, groups=groups, rep_in=rep_x)
        return kept_stream(stream, routing).concat(reps)

    def after_block(self, stream: Stream, state: SparsityState, key: str) -> Stream:
        merged = state.stash.pop(key, None)
        if merged is None:
            return stream
        source, routing = merged.source, merged.routing
        k = routing.keep.shape[1]
        delta = stream.x[:, k:] - merged.rep_in
        rest_x = gather_rows(source.x, routing.rest) + gather_rows(delta, merged.groups)
        # Scatter straight back into the pre-split order: no concatenation, no sort.
        c = stream.x.shape[-1]
        out = stream.x.new_empty(source.x.shape[0], source.count, c)
        out = out.scatter(1, routing.keep.unsqueeze(-1).expand(-1, -1, c), stream.x[:, :k])
        out = out.scatter(1, routing.rest.unsqueeze(-1).expand(-1, -1, c), rest_x)
        return source.with_x(out)

    def reactivate(self, stream: Stream, state: SparsityState, key: str) -> Stream:
        return stream

    def restore(self, stream: Stream, state: SparsityState, key: str) -> Stream:
        return self.after_block(stream, state, key).sorted()


def _group_sum(values: Tensor, groups: Tensor, num_groups: int) -> Tensor:
    """Sum of `values` `[B, N, ...]` per group id `[B, N]`: `[B, G, ...]`."""
    out = values.new_zeros(values.shape[0], num_groups, *values.shape[2:])
    idx = groups.reshape(*groups.shape, *[1] * (values.dim() - 2)).expand_as(values)
    return out.scatter_add(1, idx, values)


__all__ = ["DropBuffer", "MergeBuffer", "StoreBuffer", "kept_stream", "stash_bytes"]
