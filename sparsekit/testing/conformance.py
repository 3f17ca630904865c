"""The conformance kit: checks that every registered strategy must pass on synthetic streams.

Each check builds the strategy for a small synthetic detector (`sparsekit.testing.synthetic`),
runs token and query streams through its sites with simple real blocks in between, and raises
`AssertionError` with a message when the strategy breaks a rule of the house. `run_checks`
runs them all.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from sparsekit import registry
from sparsekit.errors import describe_error
from sparsekit.sparsity import Strategy
from sparsekit.testing.synthetic import (
    BATCH,
    KINDS,
    NUM_CLASSES,
    SHIFT,
    SPEC,
    PassResult,
    SyntheticBlock,
    build_strategy,
    run_pass,
    synthetic_batch,
    synthetic_streams,
)

# A linear warm-up long enough that the kit's steps 0 and half of it fall inside it.
WARMUP_STEPS = 100
WARMUP = {"warmup": "linear", "warmup_steps": WARMUP_STEPS}


def _mode(training: bool) -> str:
    return "training" if training else "inference"


def index_problem(index: Tensor, total: int) -> str | None:
    """What is wrong with a complete stream's `index` `[R, total]`, or None if every row is
    `0 .. total - 1` in order."""
    want = torch.arange(total, device=index.device)
    for r, row in enumerate(index):
        if torch.equal(row, want):
            continue
        inside = row[(row >= 0) & (row < total)]
        counts = torch.bincount(inside, minlength=total)
        missing = (counts == 0).nonzero().flatten().tolist()
        repeated = (counts > 1).nonzero().flatten().tolist()
        if missing or repeated:
            return (
                f"row {r} lost items {missing[:5]} and holds items {repeated[:5]} more than "
                "once: every original item must come back exactly once"
            )
        p = int((row != want).nonzero()[0])
        return (
            f"row {r} holds every item but out of order (position {p} holds item "
            f"{int(row[p])}): sort the stream back (`Stream.sorted`)"
        )
    return None


def assert_dense_layout(result: PassResult, what: str) -> None:
    """Every kind came back complete, in order, bit-exactly as it went in (identity blocks)."""
    for kind, original in result.inputs.items():
        out = result.outputs[kind]
        for part, got, want in (("x", out.x, original.x), ("index", out.index, original.index)):
            assert (got.dtype, got.device) == (want.dtype, want.device), (
                f"{kind} stream's {part} is {got.dtype} on {got.device} after finish ({what}); "
                f"it went in as {want.dtype} on {want.device}: the layers after the last site "
                "expect the stream as they handed it"
            )
        assert out.count == original.total, (
            f"{kind} stream has {out.count} items after finish ({what}); expected all "
            f"{original.total}"
        )
        problem = index_problem(out.index, original.total)
        assert problem is None, f"{kind} items after finish ({what}): {problem}"
        same = (out.x.detach() == original.x).all(-1)
        if not bool(same.all()):
            r, i = (~same).nonzero()[0].tolist()
            raise AssertionError(
                f"{kind} features changed through identity blocks ({what}): item {i} of row "
                f"{r} came back with other values; kept, stored and merged items keep theirs "
                "exactly (a straight-through mask's forward value is exactly 0 or 1)"
            )
        for name, value in original.fields.items():
            assert name in out.fields and torch.equal(out.fields[name], value), (
                f"{kind} field {name!r} changed ({what})"
            )


def assert_residuals_accounted(result: PassResult, what: str) -> None:
    """With blocks that add `SHIFT`, each item came back with one `SHIFT` per block that
    processed it, and at most one more per block that processed a representative in its
    row: no stale features, no unmerge that flips, repeats or shares out a residual."""
    for kind, original in result.inputs.items():
        out = result.outputs[kind]
        steps = (out.x.detach() - original.x) / SHIFT  # [R, total, C]
        got = steps.mean(-1)
        # A whole number of residuals, alike in every channel.
        whole = ((steps - got.unsqueeze(-1)).abs().amax(-1) < 1e-3) & (
            (got - got.round()).abs() < 1e-3
        )
        processed, represented = result.processed[kind], result.represented[kind]
        # A representative's residual reaches the items it stands for only through an
        # unmerge; a fused token that unmerges nothing (EViT's) leaves them as dropped.
        bad = ~whole | (got < processed - 1e-3) | (got > processed + represented + 1e-3)
        if not bool(bad.any()):
            continue
        r, i = (bad.nonzero()[0]).tolist()
        k, p, m = float(got[r, i]), int(processed[r, i]), int(represented[r, i])
        through = f"{p} blocks processed it" + (f" and {m} a representative of it" if m else "")
        if not bool(whole[r, i]):
            hint = (
                "an unmerge must give each merged item its representative's whole residual "
                "(output minus input), not a share of it"
            )
        elif k < p and not m:
            hint = (
                "stale features: restore and reactivate must return each item as the last "
                "block that processed it left it"
            )
        elif m:
            hint = (
                "a merged item gets its representative's residual (output minus input) once "
                "for every block the representative went through: the unmerge flips or "
                "repeats it, or features went stale"
            )
        else:
            hint = "it came back with the residual of a block that never processed it"
        raise AssertionError(
            f"{kind} item {i} of row {r} came back with {k:.2f} blocks' residuals after "
            f"finish ({what}), but {through}: {hint}"
        )


def check_restores_dense_layout(cls: type[Strategy], tkr: float) -> None:
    """After `finish` every item is back, in order: bit-exactly as it went in through identity
    blocks (also early in a linear warm-up); through blocks that shift features, with the
    residual of every block that processed it and of no block that did not process it or a
    representative of it; and no hook changes the streams, queries or batch it is handed in
    place."""
    for training in (False, True):
        result = run_pass(build_strategy(cls, tkr), training=training, identity=True)
        mode = _mode(training)
        assert not result.mutated, (
            f"{result.mutated[0]} in place ({mode}); work on copies: the detector still "
            "holds what it hands a strategy"
        )
        assert_dense_layout(result, mode)
        assert not result.malformed, f"the stream at {result.malformed[0]} ({mode})"
        shifted = run_pass(build_strategy(cls, tkr), training=training, identity=False, shift=True)
        assert_residuals_accounted(shifted, mode)
    for step in (0, WARMUP_STEPS // 2):
        what = f"training, step {step} of a linear warm-up over {WARMUP_STEPS}"
        strategy = build_strategy(cls, tkr, overrides=WARMUP)
        try:
            result = run_pass(strategy, training=True, identity=True, step=step)
        except Exception as err:
            # Early in a warm-up keep ratios are near dense and a site may route nothing.
            raise AssertionError(
                f"{what} (keep ratios near dense, some sites route nothing): "
                f"{describe_error(err, inside=__file__)}"
            ) from err
        assert_dense_layout(result, what)


def assert_sites_keep_plan(strategy: Strategy, result: PassResult, mode: str) -> None:
    """Each site processed `planned_fractions` of the layout within `count_tolerance`."""
    for kind in KINDS:
        planned = strategy.planned_fractions(kind)
        slack = strategy.count_tolerance(kind)
        for layer, fraction in enumerate(planned):
            got = result.counts[f"{kind}.{layer}"]
            total = result.site_totals[f"{kind}.{layer}"]
            want = fraction * total
            assert abs(got - want) <= slack, (
                f"{kind}.{layer} processed {got} of {total} items ({mode}); the schedule "
                f"(`planned_fractions`) says {fraction:.3f} ({want:.1f}), tolerance {slack}"
            )


def assert_sites_recorded(result: PassResult, exact: bool, mode: str) -> None:
    """Every site recorded what its block processed (`state.record(ctx, stream)`)."""
    for name, count in result.counts.items():
        assert name in result.state.fractions, (
            f"{name} was not recorded ({mode}): a strategy that writes its own `enter` ends it "
            "with `state.record(ctx, stream)` on the stream the block processes"
        )
        if not exact:
            continue
        fraction = result.state.fractions[name]
        total = result.site_totals[name]
        want = count / total
        recorded = result.state.indices.get(name)
        assert math.isclose(fraction, want) and (
            recorded is not None and torch.equal(recorded, result.site_index[name])
        ), (
            f"{name} recorded a keep fraction of {fraction:.3f} but its block processed {count} "
            f"of {total} items ({want:.3f}) ({mode}): record the stream the "
            "block processes, after thinning"
        )


def check_keep_counts(cls: type[Strategy], tkr: float) -> None:
    """Each site processes the scheduled number of distinct items, within the strategy's
    tolerance (in training too, where the strategy removes items there), its stream's fields
    belong to its items, and it records its keep fraction in the pass's state."""
    for training in (False, True):
        strategy = build_strategy(cls, tkr)
        result = run_pass(strategy, training=training, identity=False)
        mode = _mode(training)
        assert not result.malformed, f"the stream at {result.malformed[0]} ({mode})"
        thinned = any(result.counts[n] < result.site_totals[n] for n in result.counts)
        if not training or thinned:  # masked training (DynamicViT's) removes nothing
            assert_sites_keep_plan(strategy, result, mode)
        assert_sites_recorded(result, exact=not training, mode=mode)


def module_attributes(module: nn.Module) -> dict[str, tuple[int, int | None]]:
    """Every plain attribute of a module and its submodules: the identity of its value (and
    the length of a list, dict or set), to tell whether a pass set or changed one."""
    internal = set(vars(nn.Module())) | {"training"}
    out = {}
    for path, sub in module.named_modules():
        for attr, value in vars(sub).items():
            if attr in internal:
                continue
            size = len(value) if isinstance(value, list | dict | set) else None
            out[f"{path}.{attr}" if path else attr] = (id(value), size)
    return out


def check_seeded_determinism(cls: type[Strategy], tkr: float) -> None:
    """The same seed gives the same result, in training and at inference: from two instances,
    and on a second pass of the same instance (per-pass state lives in the `SparsityState`,
    never on the module).

    Both passes start torch's global generator alike: the trainer seeds it and keeps its state
    in every checkpoint, so a scorer's dropout or `F.gumbel_softmax`, which draw from it, are
    as reproducible as `ctx.generator` (the pass's own generator, seeded per process)."""
    for training in (False, True):
        strategy = build_strategy(cls, tkr)
        a = run_pass(strategy, training=training, identity=False, seed=3, global_seed=11)
        b = run_pass(
            build_strategy(cls, tkr), training=training, identity=False, seed=3, global_seed=11
        )
        for kind in KINDS:
            same = torch.equal(a.outputs[kind].x, b.outputs[kind].x) and torch.equal(
                a.outputs[kind].index, b.outputs[kind].index
            )
            assert same, (
                f"{kind} output differs between two runs with seed 3 (training={training}): "
                "draw random numbers from `ctx.generator` (or torch's global generator, which "
                "the trainer seeds), never from the clock, os.urandom or an unseeded generator"
            )
        # Compared after the first pass, so that a cache made once (a table) is no state.
        before = module_attributes(strategy)
        c = run_pass(strategy, training=training, identity=False, seed=3, global_seed=11)
        changed = sorted(k for k, v in module_attributes(strategy).items() if before.get(k) != v)
        assert not changed, (
            f"the strategy sets {', '.join(changed[:4])} on itself in every forward pass "
            f"(training={training}): per-pass state (stashes, routings, scores) belongs in "
            "the SparsityState handed to every call, never on the module"
        )
        for kind in KINDS:
            same = torch.equal(a.outputs[kind].x, c.outputs[kind].x) and torch.equal(
                a.outputs[kind].index, c.outputs[kind].index
            )
            assert same, (
                f"{kind} output of a second pass with seed 3 differs from the first on the same "
                f"strategy instance (training={training}): per-pass state belongs in the "
                "SparsityState, never on the module"
            )


def parameter_groups(strategy: Strategy) -> dict[str, list[tuple[str, nn.Parameter]]]:
    """Trainable parameters by the policy that holds them (`policies.<kind>`); the others
    (a strategy's own scorers) in one group of the strategy's own."""
    groups: dict[str, list[tuple[str, nn.Parameter]]] = {}
    policies = getattr(strategy, "policies", None)
    for name, p in strategy.named_parameters():
        if not p.requires_grad:
            continue
        parts = name.split(".")
        by_policy = isinstance(policies, nn.ModuleDict) and parts[0] == "policies"
        groups.setdefault(".".join(parts[:2]) if by_policy else "strategy", []).append((name, p))
    return groups


def check_gradients_reach_scorers(cls: type[Strategy], tkr: float) -> None:
    """In training, the loss's gradients reach the trainable parameters of every policy
    (each stream's scorer), or any trainable parameter of a strategy without policies."""
    strategy = build_strategy(cls, tkr)
    groups = parameter_groups(strategy)
    if not groups:
        return
    result = run_pass(strategy, training=True, identity=False)
    loss = torch.stack([out.x.square().mean() for out in result.outputs.values()]).sum()
    loss = loss + sum(result.losses.values(), torch.zeros(()))
    if loss.requires_grad:
        loss.backward()

    def reached(params: list[tuple[str, nn.Parameter]]) -> bool:
        return any(p.grad is not None and bool(p.grad.abs().sum() > 0) for _, p in params)

    policies = {k: v for k, v in groups.items() if k != "strategy"}
    required = policies or groups
    for group, params in required.items():
        names = ", ".join(n for n, _ in params[:4])
        where = "any of" if group == "strategy" else f"the {group} parameters among"
        assert reached(params), (
            f"no gradient reached {where} the {len(params)} trainable parameters ({names}, ...) "
            "in training: is the score detached, or the router not differentiable (its "
            "straight-through mask scales the kept and set-aside items)?"
        )
    for _, params in groups.items():
        for name, p in params:
            if p.grad is not None:
                assert torch.isfinite(p.grad).all(), f"gradient of {name} is not finite"


def check_batch_rows_independent(cls: type[Strategy], tkr: float) -> None:
    """Batches of one sample (one row of queries) and of several run, every sample and view
    gets its full layout back, and at inference no sample's result depends on another's
    inputs."""
    for size in (1, 3):
        try:
            result = run_pass(build_strategy(cls, tkr), training=False, identity=False, batch=size)
        except Exception as err:
            raise AssertionError(
                f"inference with batch {size} ({size * SPEC.views} token rows, {size} query "
                f"rows): {describe_error(err, inside=__file__)}; keep the batch dimension "
                "(`squeeze(-1)`, not `squeeze()`) and size nothing by a fixed batch"
            ) from err
        for kind in KINDS:
            rows = size * (SPEC.views if kind == "backbone" else 1)
            out = result.outputs[kind]
            assert out.x.dim() == 3 and out.x.shape[0] == rows, (
                f"{kind} output with batch {size} has shape {tuple(out.x.shape)}; expected "
                f"{rows} rows of [N, C]"
            )
            problem = index_problem(out.index, result.totals[kind])
            assert problem is None, f"{kind} items after finish with batch {size}: {problem}"
    # At inference only: in training a batch norm in a scorer mixes samples by design.
    other = run_pass(
        build_strategy(cls, tkr), training=False, identity=False, batch=3, perturb_first=True
    )
    for kind in KINDS:
        rows = SPEC.views if kind == "backbone" else 1  # sample 0's rows
        a, b = result.outputs[kind], other.outputs[kind]
        same = torch.equal(a.x[rows:], b.x[rows:]) and torch.equal(a.index[rows:], b.index[rows:])
        assert same, (
            f"{kind} output of samples 1 and 2 changed when only sample 0's inputs did "
            "(inference): a sample must not see another (a mean or norm over the batch "
            "dimension, one row's routing used for all)"
        )


def check_no_nan(cls: type[Strategy], tkr: float) -> None:
    """Scores, outputs and auxiliary losses are free of NaN (and outputs and losses finite),
    in training and at inference; each loss is a floating-point scalar, and `losses` hands on
    every loss the pass's state collected (the scorers' `Scores.losses`)."""
    for training in (False, True):
        result = run_pass(build_strategy(cls, tkr), training=training, identity=False)
        assert not result.nan_scores, (
            f"{result.nan_scores[0]} hold NaN (training={training}): top-k then picks "
            "arbitrary items"
        )
        for kind, out in result.outputs.items():
            assert torch.isfinite(out.x).all(), f"{kind} output has NaN/inf (training={training})"
        for name, value in result.losses.items():
            assert isinstance(value, Tensor) and value.dim() == 0, (
                f"loss {name} is {describe_value(value)} (training={training}): the trainer "
                "adds the losses up and back-propagates their sum; reduce it to a scalar "
                "(`.mean()`, `.sum()`)"
            )
            assert value.is_floating_point(), (
                f"loss {name} is {value.dtype} (training={training}); a loss is a float tensor"
            )
            assert torch.isfinite(value).all(), f"loss {name} is not finite (training={training})"
        dropped = sorted(set(result.state.losses) - set(result.losses))
        assert not dropped, (
            f"losses() leaves out {', '.join(dropped)}, which the pass collected in "
            f"state.losses (training={training}): start from `super().losses(state, targets)` "
            "(or `dict(state.losses)`) and add yours"
        )


def describe_value(value: object) -> str:
    """A loss value in a few words: a tensor's shape, or its type."""
    if isinstance(value, Tensor):
        return f"a tensor of shape {tuple(value.shape)}"
    return f"a {type(value).__name__}, not a tensor"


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


__all__ = [
    "BATCH",
    "CHECKS",
    "KINDS",
    "NUM_CLASSES",
    "RATIOS",
    "SPEC",
    "CheckResult",
    "PassResult",
    "SyntheticBlock",
    "build_strategy",
    "run_checks",
    "run_pass",
    "synthetic_batch",
    "synthetic_streams",
]
