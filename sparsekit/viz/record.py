"""Recording what every site's block processes, without touching the detector or the strategy.

`RecordingStrategy` wraps the strategy a run was built with: it delegates every hook to it
unchanged and, while a `capture()` is open, notes at each site the original positions of the
active items (and, for queries, where every query's reference point was last known). The
record is a per-pass object handed to the caller; nothing is left on the model or the
wrapper once the capture closes.

    recorder = RecordingStrategy(model.strategy)
    model.strategy = recorder
    with recorder.capture() as record:
        output = model(batch)
    record.categories("backbone")  # [S, B*V, N]: kept / stored / reactivated / dropped
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor

from sparsekit.sparsity import SiteContext, SparsityState, Strategy, Stream
from sparsekit.sparsity.site import SiteKind
from sparsekit.sparsity.stream import VIEW, view_rows
from sparsekit.viz.stages import categories, stage_starts

# Query fields kept by the record after the decoder (the final predictions).
_FINAL_FIELDS = ("ref", "logits", "boxes")


@dataclass
class SiteRecord:
    """What the block at one site processed.

    Attributes:
        kind: "backbone" or "decoder".
        layer: the site's layer.
        index: original positions of the active items `[R, N]` (R = B*V images or B samples).
        total: items in the dense layout.
        ref: for query streams, every query's latest known reference point `[R, total, 3]`
            (active ones where this block anchors them, others where they were set aside);
            None for tokens.
        after: original positions of the stream once the block has run `[R, M]` (a merge
            buffer puts its merged items back there); None until the site's `exit`.
    """

    kind: SiteKind
    layer: int
    index: np.ndarray
    total: int
    ref: np.ndarray | None = None
    after: np.ndarray | None = None

    @property
    def name(self) -> str:
        """The site's name, e.g. `backbone.3`."""
        return f"{self.kind}.{self.layer}"


@dataclass
class PassRecord:
    """One forward pass as the sites saw it.

    Attributes:
        sites: every site in call order.
        final: per kind, the complete stream after `finish`, in original order, without its
            features (`x` is `[R, N, 0]`); queries keep the fields `ref` `[B, Q, 3]`, `logits`
            `[B, Q, K]` and `boxes` `[B, Q, 10]` (their final predictions).
        state: the pass's sparsity state (a capture records one pass only).
    """

    sites: list[SiteRecord] = field(default_factory=list)
    final: dict[str, Stream] = field(default_factory=dict)
    state: SparsityState | None = None
    _known_ref: dict[str, Tensor] = field(default_factory=dict, repr=False)

    def of_kind(self, kind: SiteKind) -> list[SiteRecord]:
        """The sites of one kind, in call order."""
        return [s for s in self.sites if s.kind == kind]

    def categories(self, kind: SiteKind) -> np.ndarray:
        """Category (`sparsekit.viz.stages`) of every item at every site of a kind `[S, R, N]`."""
        sites = self.of_kind(kind)
        if not sites:
            return np.zeros((0, 0, 0), dtype=np.int8)
        after = [s.index if s.after is None else s.after for s in sites]
        return categories([s.index for s in sites], sites[0].total, after)

    def stage_starts(self, kind: SiteKind) -> list[int]:
        """Positions (into `of_kind(kind)`) of the sites where a new active set begins."""
        sites = self.of_kind(kind)
        return stage_starts([s.index for s in sites], sites[0].total) if sites else []

    def bind(self, state: SparsityState) -> None:
        """Attach to the pass of `state`; a second pass inside one capture is an error."""
        if self.state is None:
            self.state = state
        elif self.state is not state:
            raise RuntimeError("a capture records one forward pass; open one capture per pass")

    def add_site(self, ctx: SiteContext, before: Stream, after: Stream) -> None:
        """Note the site `ctx`, entered with `before`, whose block processes `after`."""
        ref = None
        if "ref" in after.fields:
            known = self._known_ref.get(ctx.kind)
            if known is None:
                rows = after.index.shape[0]
                known = after.fields["ref"].new_full((rows, after.total, 3), float("nan"))
            for stream in (before, after):
                known = _scatter_ref(known, stream)
            self._known_ref[ctx.kind] = known
            ref = _numpy(known)
        index, total = _image_rows(after, ctx.spec.views)
        self.sites.append(SiteRecord(ctx.kind, ctx.layer, index, total, ref))

    def add_exit(self, ctx: SiteContext, stream: Stream) -> None:
        """Note the stream that leaves the block at site `ctx` (after the buffer's
        `after_block`)."""
        for site in reversed(self.sites):
            if (site.kind, site.layer) == (ctx.kind, ctx.layer):
                site.after = _image_rows(stream, ctx.spec.views)[0]
                return

    def add_final(self, ctx: SiteContext, stream: Stream) -> None:
        """Note the complete stream of a kind after `finish`."""
        fields = {
            k: v.detach().cpu().clone() for k, v in stream.fields.items() if k in _FINAL_FIELDS
        }
        index = stream.index.detach().cpu().clone()
        self.final[ctx.kind] = Stream(
            x=torch.empty(*index.shape, 0), index=index, total=stream.total, fields=fields
        )


def _scatter_ref(known: Tensor, stream: Stream) -> Tensor:
    """`known` `[R, total, 3]` with the reference points of `stream`'s original items put in."""
    total = known.shape[1]
    # Merge representatives have no original position: they land in a spare slot, cut after.
    index = stream.index.clamp(max=total)
    ref = stream.fields["ref"].detach().to(known.dtype)
    spare = torch.cat([known, known[:, :1]], 1)
    return spare.scatter(1, index.unsqueeze(-1).expand(-1, -1, 3), ref)[:, :total]


def _image_rows(stream: Stream, views: int) -> tuple[np.ndarray, int]:
    """A stream's original positions `[R, N]` and its layout's size; a joint token stream's
    (one row per sample) as one row per camera image, each padded with -1 to the same width."""
    if VIEW not in stream.fields:
        return _numpy(stream.index), stream.total
    per_image = stream.total // views
    return _numpy(view_rows(stream.index, stream.fields[VIEW], per_image, views)), per_image


def _numpy(t: Tensor) -> np.ndarray:
    return t.detach().cpu().numpy().copy()


class RecordingStrategy(Strategy):
    """A strategy that delegates to `inner` and records each site while a capture is open.

    Args:
        inner: the run's strategy; its decisions are unchanged.
    """

    def __init__(self, inner: Strategy) -> None:
        super().__init__(inner.config, inner.spec)
        self.inner = inner
        self._record: PassRecord | None = None

    @contextmanager
    def capture(self) -> Iterator[PassRecord]:
        """Record the forward pass run inside the `with` block into a fresh `PassRecord`."""
        record = PassRecord()
        self._record = record
        try:
            yield record
        finally:
            self._record = None

    def enter(self, stream: Stream, ctx: SiteContext, state: SparsityState) -> Stream:
        out = self.inner.enter(stream, ctx, state)
        if self._record is not None:
            self._record.bind(state)
            self._record.add_site(ctx, stream, out)
        return out

    def exit(self, stream: Stream, ctx: SiteContext, state: SparsityState) -> Stream:
        out = self.inner.exit(stream, ctx, state)
        if self._record is not None:
            self._record.add_exit(ctx, out)
        return out

    def finish(self, stream: Stream, ctx: SiteContext, state: SparsityState) -> Stream:
        out = self.inner.finish(stream, ctx, state)
        if self._record is not None:
            self._record.bind(state)
            self._record.add_final(ctx, out)
        return out

    def losses(self, state: SparsityState, targets: dict[str, Any]) -> dict[str, Tensor]:
        return self.inner.losses(state, targets)

    def planned_ratios(self, kind: SiteKind) -> dict[int, float]:
        return self.inner.planned_ratios(kind)

    def planned_fractions(self, kind: SiteKind) -> list[float]:
        return self.inner.planned_fractions(kind)

    def count_tolerance(self, kind: SiteKind) -> int:
        return self.inner.count_tolerance(kind)


__all__ = ["PassRecord", "RecordingStrategy", "SiteRecord"]
