"""Buffers: what happens to the items a router did not keep, and how the dense layout returns."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from sparsekit.sparsity.site import SparsityState
from sparsekit.sparsity.stream import Routing, Stream, gather_rows


def _gated(stream: Stream, index: Tensor, gate: Tensor | None) -> Stream:
    """The items at `index`, their features scaled by `gate` `[B, N]` (dense layout) if given."""
    part = stream.gather(index)
    if gate is None:
        return part
    return part.with_x(part.x * gather_rows(gate, index).unsqueeze(-1))


def kept_stream(stream: Stream, routing: Routing) -> Stream:
    """The kept items; in training their features are scaled by the straight-through mask."""
    return _gated(stream, routing.keep, routing.mask)


def rest_stream(stream: Stream, routing: Routing) -> Stream:
    """The items set aside; in training their features are scaled by `1 - mask`.

    The forward value is 1 (the mask is exactly 0 there), so nothing changes but the gradient:
    the straight-through estimate of a gate `m * f(x) + (1 - m) * x` has both paths, so a score
    also learns from the items it set aside whether keeping them would have helped. Scaling
    only the kept items gives the score no gradient from anything it dropped; DynamicViT's
    removal training collapsed that way (it learnt to drop the cars).
    """
    return _gated(stream, routing.rest, None if routing.mask is None else 1 - routing.mask)


def stash_bytes(state: SparsityState) -> int:
    """Bytes of features currently held in the pass's buffers: stored streams, and for a
    merge the stream before the split and its representatives' inputs (kept for the unmerge)."""
    total = 0
    for entries in state.stash.values():
        if isinstance(entries, list):
            total += sum(s.x.numel() * s.x.element_size() for s in entries if isinstance(s, Stream))
        elif isinstance(entries, _Merged):
            for t in (entries.source.x, entries.rep_in):
                total += t.numel() * t.element_size()
    return total


class _StashBuffer:
    """Keeps the rest items aside, as they were when they left the active stream."""

    def split(
        self, stream: Stream, routing: Routing, scores: Tensor, state: SparsityState, key: str
    ) -> Stream:
        state.stash.setdefault(key, []).append(rest_stream(stream, routing))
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

    Both directions are one batched product with a `[G, N]` matrix per row (the merge
    weights, and the group membership), which reads the features once instead of gathering,
    weighting and scattering them; G is small (windows per image), so the products cost a
    fraction of a block.
    """

    def split(
        self, stream: Stream, routing: Routing, scores: Tensor, state: SparsityState, key: str
    ) -> Stream:
        b, n = stream.x.shape[:2]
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
        w = w / torch.gather(wsum, 1, groups)
        # Row b of `weights` `[B, G, N]`: each merged item's weight in its group's column.
        weights = w.new_zeros(b, g * n).scatter(1, groups * n + routing.rest, w).view(b, g, n)
        rep_x = torch.bmm(weights.to(stream.x.dtype), stream.x)
        fields = {}
        for name, value in stream.fields.items():
            summed = torch.bmm(weights, value.reshape(b, n, -1).to(weights.dtype))
            summed = summed.view(b, g, *value.shape[2:])
            fields[name] = (
                summed.round().to(value.dtype) if not value.is_floating_point() else summed
            )
        # Representatives sit outside the dense layout: their indices start at `total`.
        rep_index = stream.total + torch.arange(g, device=scores.device).expand(b, g)
        reps = Stream(x=rep_x, index=rep_index, total=stream.total, fields=fields)
        state.stash[key] = _Merged(source=stream, routing=routing, groups=groups, rep_in=rep_x)
        state.peak_buffer_bytes = max(state.peak_buffer_bytes, stash_bytes(state))
        return kept_stream(stream, routing).concat(reps)

    def after_block(self, stream: Stream, state: SparsityState, key: str) -> Stream:
        merged = state.stash.pop(key, None)
        if merged is None:
            return stream
        source, routing = merged.source, merged.routing
        b, n = source.x.shape[:2]
        k, g = routing.keep.shape[1], merged.rep_in.shape[1]
        delta = stream.x[:, k:] - merged.rep_in  # [B, G, C]: each representative's residual
        # Merged items: their input plus their group's residual (`member` `[B, N, G]` one-hot);
        # kept items: overwritten with what the block made of them.
        member = delta.new_zeros(b, n * g)
        member = member.scatter(1, routing.rest * g + merged.groups, 1.0).view(b, n, g)
        out = source.x + torch.bmm(member, delta)
        c = out.shape[-1]
        out.scatter_(1, routing.keep.unsqueeze(-1).expand(-1, -1, c), stream.x[:, :k].to(out.dtype))
        return source.with_x(out)

    def reactivate(self, stream: Stream, state: SparsityState, key: str) -> Stream:
        return stream

    def restore(self, stream: Stream, state: SparsityState, key: str) -> Stream:
        return self.after_block(stream, state, key).sorted()


__all__ = ["DropBuffer", "MergeBuffer", "StoreBuffer", "kept_stream", "stash_bytes"]
