"""The conformance kit's synthetic detector: streams, blocks, and one instrumented forward pass.

`run_pass` runs a token and a query stream through every site of a small detector with simple
real blocks in between, and records, besides the outputs, what the checks need to say what a
strategy did wrong: which blocks processed each item (or a representative of it), what each
site's stream held, the inputs a hook changed in place and the scores that were NaN.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import torch
from torch import Tensor, nn

from sparsekit.sparsity import (
    KEY_POLICY,
    AttentionTaps,
    DetectorSpec,
    Scores,
    SiteContext,
    SparsityState,
    Strategy,
    Stream,
)
from sparsekit.sparsity.site import SiteKind
from sparsekit.sparsity.strategy import StrategyConfig
from sparsekit.sparsity.stream import VIEW, join_views

SPEC = DetectorSpec(
    backbone_layers=6,
    backbone_dim=32,
    global_layers=(1, 3, 5),
    window=4,
    grid=(8, 12),
    views=2,
    decoder_layers=4,
    decoder_dim=32,
    num_queries=40,
)
BATCH = 2
NUM_CLASSES = 10  # nuScenes' detection classes: K of the query stream's "logits"
KINDS: tuple[SiteKind, ...] = ("backbone", "decoder")
# What a `shift` block adds to every feature: a power of two, so sums of it stay exact.
SHIFT = 0.25


def synthetic_batch(spec: DetectorSpec, batch: int, seed: int) -> dict[str, Tensor]:
    """Camera calibration and ego pose for `batch` samples: a ring of cameras around the ego."""
    g = torch.Generator().manual_seed(seed)
    intr = torch.tensor([[200.0, 0, 176], [0, 200.0, 64], [0, 0, 1]]).expand(
        batch, spec.views, 3, 3
    )
    extr = torch.zeros(batch, spec.views, 4, 4)
    for v in range(spec.views):
        yaw = 2 * math.pi * v / spec.views
        c, s = math.cos(yaw), math.sin(yaw)
        # camera-from-ego: camera z looks along the ego's (c, s, 0), camera y points down.
        rot = torch.tensor([[-s, c, 0.0], [0, 0, -1.0], [c, s, 0]])
        extr[:, v, :3, :3] = rot
        extr[:, v, :3, 3] = -rot @ torch.tensor([1.0, 0, 1.5])
        extr[:, v, 3, 3] = 1
    pose = torch.eye(4).repeat(batch, 1, 1)
    pose[:, :2, 3] = torch.randn(batch, 2, generator=g) * 10
    return {
        "intrinsics": intr.clone(),
        "extrinsics": extr,
        "ego_pose": pose,
        "image_size": torch.tensor([128, 352]),
    }


def synthetic_streams(spec: DetectorSpec, batch: int, seed: int) -> tuple[Stream, Stream]:
    """A token stream `[B*V, H*W, C]` with grid positions and a query stream `[B, Q, D]`.

    The query stream carries every field the detector's decoder gives its queries (see
    `sparsekit.model.decoder`): `"ref"` `[B, Q, 3]`, `"logits"` `[B, Q, K]`, `"boxes"`
    `[B, Q, 10]` (centre first) and `"context"` `[B, Q, D]`, so that a scorer reading any of
    them runs here as it does in the detector.
    """
    g = torch.Generator().manual_seed(seed)
    rows, cols = spec.grid
    n = rows * cols
    tokens = torch.randn(batch * spec.views, n, spec.backbone_dim, generator=g)
    pos = torch.stack(torch.meshgrid(torch.arange(rows), torch.arange(cols), indexing="ij"), -1)
    pos = pos.reshape(1, n, 2).expand(batch * spec.views, n, 2)
    queries = torch.randn(batch, spec.num_queries, spec.decoder_dim, generator=g)
    ref = torch.rand(batch, spec.num_queries, 3, generator=g)
    logits = torch.randn(batch, spec.num_queries, NUM_CLASSES, generator=g)
    boxes = torch.randn(batch, spec.num_queries, 10, generator=g)
    boxes[..., :3] = ref
    context = torch.randn(batch, spec.num_queries, spec.decoder_dim, generator=g)
    fields = {"ref": ref, "logits": logits, "boxes": boxes, "context": context}
    return Stream.dense(tokens, {"pos": pos}), Stream.dense(queries, fields)


def first_sample_replaced(
    spec: DetectorSpec, batch: int, seed: int
) -> tuple[Stream, Stream, dict[str, Tensor]]:
    """The synthetic inputs of `seed` with sample 0 (its views' tokens, its queries, its ego
    pose) taken from another seed: the other samples' rows are unchanged."""
    tokens, queries = synthetic_streams(spec, batch, seed)
    data = synthetic_batch(spec, batch, seed)
    other_tokens, other_queries = synthetic_streams(spec, batch, seed + 1000)
    other_data = synthetic_batch(spec, batch, seed + 1000)

    def first_from(mine: Tensor, other: Tensor, rows: int) -> Tensor:
        return torch.cat([other[:rows], mine[rows:]])

    v = spec.views
    tokens = replace(tokens, x=first_from(tokens.x, other_tokens.x, v))
    queries = replace(
        queries,
        x=first_from(queries.x, other_queries.x, 1),
        fields={k: first_from(t, other_queries.fields[k], 1) for k, t in queries.fields.items()},
    )
    data = {**data, "ego_pose": first_from(data["ego_pose"], other_data["ego_pose"], 1)}
    return tokens, queries, data


class SyntheticBlock(nn.Module):
    """A residual block: `mix` mixes items (through their mean) like attention would,
    `identity` returns its input, `shift` adds `SHIFT` to every feature of every item."""

    def __init__(self, dim: int, mode: Literal["mix", "identity", "shift"]) -> None:
        super().__init__()
        self.mode = mode
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: Tensor) -> Tensor:
        if self.mode == "identity":
            return x
        if self.mode == "shift":
            return x + SHIFT
        return x + torch.tanh(self.proj(x + x.mean(1, keepdim=True)))


@dataclass
class PassResult:
    """What one synthetic forward pass produced, and what the kit saw of it.

    Attributes:
        outputs: the stream `finish` returned, per kind.
        state: the pass's `SparsityState`.
        counts: items per row each site's block processed, by site name.
        totals: the dense size of each kind.
        losses: `strategy.losses` of the pass.
        inputs: the stream handed to the first site of each kind.
        site_index: the `index` of the stream each site's block processed, by site name.
        site_totals: the size of the layout each site's stream indexes (`Stream.total`): the
            kind's total, or a sample's tokens of all views for a joint stream (`join_views`).
        processed: per kind `[R, total]`, how many blocks processed each item (an item
            whose `KEY_POLICY` is 0 is masked out, not processed).
        represented: per kind `[R, total]`, how many blocks processed a representative
            (an item past the layout) in the item's row while the item itself was left out.
        malformed: sites whose stream is no stream: shapes, repeated items, stray fields.
        mutated: inputs a hook changed in place.
        nan_scores: sites where a scorer module returned NaN scores.
    """

    outputs: dict[str, Stream]
    state: SparsityState
    counts: dict[str, int]
    totals: dict[str, int]
    losses: dict[str, Tensor]
    inputs: dict[str, Stream] = field(default_factory=dict)
    site_index: dict[str, Tensor] = field(default_factory=dict)
    site_totals: dict[str, int] = field(default_factory=dict)
    processed: dict[str, Tensor] = field(default_factory=dict)
    represented: dict[str, Tensor] = field(default_factory=dict)
    malformed: list[str] = field(default_factory=list)
    mutated: list[str] = field(default_factory=list)
    nan_scores: list[str] = field(default_factory=list)


def build_strategy(
    cls: type[Strategy],
    tkr: float,
    spec: DetectorSpec = SPEC,
    overrides: dict[str, Any] | None = None,
) -> Strategy:
    """The strategy with its default config at keep ratio `tkr` (and `overrides` of config
    keys the config has)."""
    config_cls = cls.config_class
    names = {f.name for f in dataclasses.fields(config_cls)}
    kwargs: dict[str, Any] = {"tkr": tkr} if "tkr" in names else {}
    kwargs.update({k: v for k, v in (overrides or {}).items() if k in names})
    config: StrategyConfig = config_cls(**kwargs)
    config.validate()
    torch.manual_seed(0)
    return cls(config, spec)


def snapshot(stream: Stream) -> Stream:
    """A detached copy of a stream's tensors, to tell later whether it was changed in place."""
    return Stream(
        x=stream.x.detach().clone(),
        index=stream.index.clone(),
        total=stream.total,
        fields={k: v.detach().clone() for k, v in stream.fields.items()},
    )


def changes(before: Stream, after: Stream) -> list[str]:
    """The parts (`x`, `index`, `field 'ref'`) of `after` that differ from its `snapshot`."""
    parts: list[tuple[str, Tensor, Tensor | None]] = [
        ("x", before.x, after.x),
        ("index", before.index, after.index),
    ]
    parts += [(f"field {k!r}", v, after.fields.get(k)) for k, v in before.fields.items()]
    return [
        name
        for name, old, new in parts
        if new is None or new.shape != old.shape or not torch.equal(new.detach(), old)
    ]


def stream_problems(stream: Stream, original: Stream) -> list[str]:
    """What is wrong with a site's stream: shapes that disagree, an item twice in a row,
    or a field whose values are not its items' (fields travel with their items)."""
    if stream.x.dim() != 3 or stream.index.shape != stream.x.shape[:2]:
        return [f"index {tuple(stream.index.shape)} does not match x {tuple(stream.x.shape)}"]
    rows, n = stream.index.shape
    if rows != original.x.shape[0]:
        return [f"{rows} rows where the input has {original.x.shape[0]}"]
    problems = [
        f"field {k!r} has shape {tuple(v.shape)} for x {tuple(stream.x.shape)}"
        for k, v in stream.fields.items()
        if v.shape[:2] != (rows, n)
    ]
    index = stream.index
    inside = (index >= 0) & (index < stream.total)
    if bool((index < 0).any()):
        problems.append(f"negative index {int(index.min())}")
    hits = torch.zeros(rows, stream.total + 1, dtype=torch.long)
    hits.scatter_add_(1, torch.where(inside, index, stream.total), torch.ones_like(index))
    repeated = (hits[:, : stream.total] > 1).nonzero()
    if len(repeated):
        r, i = repeated[0].tolist()
        problems.append(f"row {r} holds item {i} {int(hits[r, i])} times")
    if problems:
        return problems
    safe = torch.where(inside, index, 0)
    for name, value in original.fields.items():
        got = stream.fields.get(name)
        if got is None:
            problems.append(f"field {name!r} is missing")
            continue
        want = torch.gather(
            value, 1, safe.reshape(*safe.shape, *([1] * (value.dim() - 2))).expand(got.shape)
        )
        same = (got.detach() == want).reshape(rows, n, -1).all(-1) | ~inside
        if not bool(same.all()):
            r, p = (~same).nonzero()[0].tolist()
            problems.append(
                f"field {name!r} at row {r}, position {p} is not that of item "
                f"{int(index[r, p])}: gather the fields with the items (`Stream.gather`)"
            )
    return problems


def processed_items(stream: Stream) -> tuple[Tensor, Tensor]:
    """`[R, total]` booleans: the items a block processes, and those it leaves out while a
    representative (an index past the layout) stands in their row."""
    index = stream.index
    total = stream.total
    active = (index >= 0) & (index < total)
    policy = stream.fields.get(KEY_POLICY)
    if policy is not None:  # a soft keep policy masks items out without removing them
        active = active & (policy.detach() > 0.5)
    out = torch.zeros(index.shape[0], total + 1, dtype=torch.bool)
    out.scatter_(1, torch.where(active, index, total), True)
    processed = out[:, :total]
    has_reps = (index >= total).any(1, keepdim=True)
    return processed, has_reps & ~processed


class ScoreWatch:
    """Forward hooks on a strategy's modules that note where a `Scores` output holds NaN."""

    def __init__(self, strategy: Strategy) -> None:
        self.site = ""
        self.found: list[str] = []
        self.handles = [
            module.register_forward_hook(self.hook(name or "strategy"))
            for name, module in strategy.named_modules()
        ]

    def hook(self, name: str) -> Any:
        def check(module: nn.Module, args: Any, output: Any) -> None:
            if isinstance(output, Scores) and bool(torch.isnan(output.score).any()):
                self.found.append(f"{self.site}: scores of {name}")

        return check

    def remove(self) -> None:
        for handle in self.handles:
            handle.remove()


TAP_SAMPLES = 8  # sampling points per query in the synthetic decoder's taps


def synthetic_taps(stream: Stream, spec: DetectorSpec, seed: int) -> AttentionTaps:
    """Where a synthetic decoder layer's cross-attention read, for the active queries of
    `stream`: as the detector hands them to a `wants_attention` strategy's `exit` in training
    (`TAP_SAMPLES` samples a query, each in a camera, at a position in [-1, 1], with weights
    that sum to 1 over a query's samples; some queries seen by no camera, their weights 0)."""
    g = torch.Generator().manual_seed(seed)
    b, n = stream.x.shape[:2]
    view = torch.randint(0, spec.views, (b, n, TAP_SAMPLES), generator=g)
    uv = torch.rand(b, n, TAP_SAMPLES, 2, generator=g) * 2 - 1
    weight = torch.rand(b, n, TAP_SAMPLES, generator=g)
    weight = weight / weight.sum(-1, keepdim=True)
    unseen = torch.rand(b, n, 1, generator=g) < 0.1
    return AttentionTaps(view=view, uv=uv, weight=weight.masked_fill(unseen, 0.0))


def run_pass(
    strategy: Strategy,
    *,
    training: bool,
    identity: bool,
    seed: int = 0,
    spec: DetectorSpec = SPEC,
    batch: int = BATCH,
    step: int = 10**6,
    shift: bool = False,
    global_seed: int | None = None,
    perturb_first: bool = False,
) -> PassResult:
    """Both streams through every site of the synthetic detector.

    Args:
        identity: blocks return their input (the dense layout must come back bit-exactly).
        shift: blocks add `SHIFT` to every feature (each item then tells how many blocks'
            residuals it came back with); wins over `identity`.
        global_seed: torch's global generator is seeded with it before the first site
            (the blocks are made beforehand); None leaves it as the blocks left it.
        perturb_first: sample 0's inputs come from another seed (`first_sample_replaced`).
    """
    strategy.train(training)
    if perturb_first:
        tokens, queries, data = first_sample_replaced(spec, batch, seed)
    else:
        tokens, queries = synthetic_streams(spec, batch, seed)
        data = synthetic_batch(spec, batch, seed)
    torch.manual_seed(seed + 1)
    mode: Literal["mix", "identity", "shift"] = (
        "shift" if shift else "identity" if identity else "mix"
    )
    blocks = {
        kind: [SyntheticBlock(spec.dim(kind), mode) for _ in range(spec.layers(kind))]
        for kind in KINDS
    }
    if global_seed is not None:
        torch.manual_seed(global_seed)
    state = SparsityState()
    gen = torch.Generator().manual_seed(seed + 2)
    result = PassResult({}, state, {}, {"backbone": tokens.total, "decoder": queries.total}, {})
    pristine_queries = snapshot(queries)
    pristine_batch = {k: v.clone() for k, v in data.items()}
    watch = ScoreWatch(strategy)
    try:
        for kind, stream in zip(KINDS, (tokens, queries), strict=True):
            result.inputs[kind] = stream
            original = snapshot(stream)
            rows, total = stream.x.shape[0], stream.total
            processed = torch.zeros(rows, total, dtype=torch.long)
            represented = torch.zeros(rows, total, dtype=torch.long)
            ctx = None
            for layer, block in enumerate(blocks[kind]):
                ctx = SiteContext(
                    kind=kind,
                    layer=layer,
                    spec=spec,
                    training=training,
                    step=step,
                    generator=gen,
                    batch=data,
                    queries=queries,
                )
                watch.site = ctx.name
                handed = snapshot(stream)
                given = stream
                stream = strategy.enter(stream, ctx, state)
                result.mutated += [
                    f"enter at {ctx.name} changed the {part} of the stream it was handed"
                    for part in changes(handed, given)
                ]
                result.counts[ctx.name] = stream.count
                result.site_index[ctx.name] = stream.index
                result.site_totals[ctx.name] = stream.total
                # A joint token stream (one row per sample) against the input joined alike.
                joint = kind == "backbone" and VIEW in stream.fields
                reference = join_views(original, spec.views) if joint else original
                problems = stream_problems(stream, reference)
                result.malformed += [f"{ctx.name}: {p}" for p in problems]
                if not problems:
                    kept, stood_in = processed_items(stream)
                    processed += kept.reshape(rows, total)
                    represented += stood_in.reshape(rows, total)
                stream = stream.with_x(block(stream.x))
                if kind == "decoder" and training and strategy.wants_attention:
                    ctx = replace(ctx, attention=synthetic_taps(stream, spec, seed + 3 + layer))
                handed, given = snapshot(stream), stream
                stream = strategy.exit(stream, ctx, state)
                result.mutated += [
                    f"exit at {ctx.name} changed the {part} of the stream it was handed"
                    for part in changes(handed, given)
                ]
            assert ctx is not None
            result.outputs[kind] = strategy.finish(stream, ctx, state)
            result.processed[kind], result.represented[kind] = processed, represented
        result.losses = strategy.losses(state, {"batch": data})
    finally:
        watch.remove()
    result.nan_scores = watch.found
    result.mutated += [
        f"a hook changed the {part} of ctx.queries" for part in changes(pristine_queries, queries)
    ]
    result.mutated += [
        f"a hook changed ctx.batch[{k!r}]"
        for k, v in pristine_batch.items()
        if not torch.equal(data[k], v)
    ]
    return result
