"""The conformance kit: checks that every registered strategy must pass on synthetic streams.

Each check builds the strategy for a small synthetic detector, runs token and query streams
through its sites with simple real blocks in between, and raises `AssertionError` with a
message when the strategy breaks a rule of the house. `run_checks` runs them all.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from sparsekit import registry
from sparsekit.errors import describe_error
from sparsekit.sparsity import DetectorSpec, SiteContext, SparsityState, Strategy, Stream
from sparsekit.sparsity.site import SiteKind
from sparsekit.sparsity.strategy import StrategyConfig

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


class SyntheticBlock(nn.Module):
    """A residual block that mixes items (through their mean) like attention would."""

    def __init__(self, dim: int, identity: bool) -> None:
        super().__init__()
        self.identity = identity
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: Tensor) -> Tensor:
        if self.identity:
            return x
        return x + torch.tanh(self.proj(x + x.mean(1, keepdim=True)))


@dataclass
class PassResult:
    """What one synthetic forward pass produced."""

    outputs: dict[str, Stream]
    state: SparsityState
    counts: dict[str, int]
    totals: dict[str, int]
    losses: dict[str, Tensor]


def build_strategy(cls: type[Strategy], tkr: float, spec: DetectorSpec = SPEC) -> Strategy:
    """The strategy with its default config at keep ratio `tkr`."""
    config_cls = cls.config_class
    names = {f.name for f in dataclasses.fields(config_cls)}
    kwargs: dict[str, Any] = {"tkr": tkr} if "tkr" in names else {}
    config: StrategyConfig = config_cls(**kwargs)
    config.validate()
    torch.manual_seed(0)
    return cls(config, spec)


def run_pass(
    strategy: Strategy,
    *,
    training: bool,
    identity: bool,
    seed: int = 0,
    spec: DetectorSpec = SPEC,
    batch: int = BATCH,
    step: int = 10**6,
) -> PassResult:
    """Both streams through every site of the synthetic detector."""
    strategy.train(training)
    tokens, queries = synthetic_streams(spec, batch, seed)
    data = synthetic_batch(spec, batch, seed)
    torch.manual_seed(seed + 1)
    blocks = {
        kind: [SyntheticBlock(spec.dim(kind), identity) for _ in range(spec.layers(kind))]
        for kind in KINDS
    }
    state = SparsityState()
    gen = torch.Generator().manual_seed(seed + 2)
    counts: dict[str, int] = {}
    outputs: dict[str, Stream] = {}
    for kind, stream in zip(KINDS, (tokens, queries), strict=True):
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
            stream = strategy.enter(stream, ctx, state)
            counts[ctx.name] = stream.count
            stream = stream.with_x(block(stream.x))
            stream = strategy.exit(stream, ctx, state)
        assert ctx is not None
        outputs[kind] = strategy.finish(stream, ctx, state)
    losses = strategy.losses(state, {"batch": data})
    return PassResult(
        outputs, state, counts, {"backbone": tokens.total, "decoder": queries.total}, losses
    )


def check_restores_dense_layout(cls: type[Strategy], tkr: float) -> None:
    """With identity blocks, the complete stream after `finish` equals the input bit-exactly."""
    tokens, queries = synthetic_streams(SPEC, BATCH, 0)
    for training in (False, True):
        result = run_pass(build_strategy(cls, tkr), training=training, identity=True)
        for kind, original in (("backbone", tokens), ("decoder", queries)):
            out = result.outputs[kind]
            mode = "training" if training else "inference"
            assert out.count == original.total, (
                f"{kind} stream has {out.count} items after finish ({mode}); expected all "
                f"{original.total}"
            )
            assert torch.equal(out.index, original.index), f"{kind} items out of order ({mode})"
            assert torch.equal(out.x.detach(), original.x), (
                f"{kind} features changed through identity blocks ({mode})"
            )
            for name, value in original.fields.items():
                assert torch.equal(out.fields[name], value), f"{kind} field {name!r} changed"


def check_keep_counts(cls: type[Strategy], tkr: float) -> None:
    """Each site processes the scheduled number of items, within the strategy's tolerance."""
    strategy = build_strategy(cls, tkr)
    result = run_pass(strategy, training=False, identity=False)
    for kind in KINDS:
        planned = strategy.planned_fractions(kind)
        total = result.totals[kind]
        slack = strategy.count_tolerance(kind)
        for layer, fraction in enumerate(planned):
            got = result.counts[f"{kind}.{layer}"]
            want = fraction * total
            assert abs(got - want) <= slack, (
                f"{kind}.{layer} processed {got} of {total} items; the schedule says "
                f"{fraction:.3f} ({want:.1f}), tolerance {slack}"
            )


def check_seeded_determinism(cls: type[Strategy], tkr: float) -> None:
    """The same seed gives the same result, in training and at inference."""
    for training in (False, True):
        a = run_pass(build_strategy(cls, tkr), training=training, identity=False, seed=3)
        b = run_pass(build_strategy(cls, tkr), training=training, identity=False, seed=3)
        for kind in KINDS:
            assert torch.equal(a.outputs[kind].x, b.outputs[kind].x), (
                f"{kind} output differs between two runs with seed 3 (training={training})"
            )
            assert torch.equal(a.outputs[kind].index, b.outputs[kind].index)


def check_gradients_reach_scorers(cls: type[Strategy], tkr: float) -> None:
    """In training, the loss's gradients reach the strategy's trainable parameters."""
    strategy = build_strategy(cls, tkr)
    params = [(n, p) for n, p in strategy.named_parameters() if p.requires_grad]
    if not params:
        return
    result = run_pass(strategy, training=True, identity=False)
    loss = torch.stack([out.x.square().mean() for out in result.outputs.values()]).sum()
    loss = loss + sum(result.losses.values(), torch.zeros(()))
    loss.backward()
    reached = [n for n, p in params if p.grad is not None and bool(p.grad.abs().sum() > 0)]
    assert reached, (
        f"no gradient reached any of the {len(params)} trainable parameters "
        f"({', '.join(n for n, _ in params[:4])}, ...)"
    )
    for name, p in params:
        if p.grad is not None:
            assert torch.isfinite(p.grad).all(), f"gradient of {name} is not finite"


def check_batch_rows_independent(cls: type[Strategy], tkr: float) -> None:
    """Batches of several samples run, and every sample and view gets its full layout back."""
    result = run_pass(build_strategy(cls, tkr), training=False, identity=False, batch=3)
    assert result.outputs["backbone"].x.shape[0] == 3 * SPEC.views
    assert result.outputs["decoder"].x.shape[0] == 3
    for kind in KINDS:
        index = result.outputs[kind].index
        want = torch.arange(result.totals[kind]).expand_as(index)
        assert torch.equal(index, want), f"{kind} rows lost or repeated items with batch 3"


def check_no_nan(cls: type[Strategy], tkr: float) -> None:
    """Outputs and auxiliary losses are finite, in training and at inference."""
    for training in (False, True):
        result = run_pass(build_strategy(cls, tkr), training=training, identity=False)
        for kind, out in result.outputs.items():
            assert torch.isfinite(out.x).all(), f"{kind} output has NaN/inf (training={training})"
        for name, value in result.losses.items():
            assert torch.isfinite(value).all(), f"loss {name} is not finite (training={training})"


CHECKS: dict[str, Callable[[type[Strategy], float], None]] = {
    "restores_dense_layout": check_restores_dense_layout,
    "keep_counts": check_keep_counts,
    "seeded_determinism": check_seeded_determinism,
    "gradients_reach_scorers": check_gradients_reach_scorers,
    "batch_rows_independent": check_batch_rows_independent,
    "no_nan": check_no_nan,
}
RATIOS = (0.5, 0.2)


@dataclass
class CheckResult:
    """One check at one keep ratio."""

    check: str
    tkr: float
    ok: bool
    message: str = ""


def run_checks(name: str) -> list[CheckResult]:
    """Every conformance check on the registered strategy `name`, at each keep ratio.

    A strategy that cannot be built at a keep ratio fails one `builds` check there instead of
    every check with the same error.
    """
    cls = registry.get(name)
    results = []
    for tkr in RATIOS:
        try:
            build_strategy(cls, tkr)
        except Exception as err:  # a failing check is reported, not raised
            results.append(CheckResult("builds", tkr, False, describe_error(err, inside=__file__)))
            continue
        for check, fn in CHECKS.items():
            try:
                fn(cls, tkr)
                results.append(CheckResult(check, tkr, True))
            except Exception as err:  # a failing check is reported, not raised
                results.append(CheckResult(check, tkr, False, describe_error(err, inside=__file__)))
    return results
