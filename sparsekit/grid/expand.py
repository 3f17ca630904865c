"""A grid expanded into runs: every row at every seed as a full recipe and a bench recipe,
validated before any work starts, so a typo in the last row fails in a second, not after the
first hour of training."""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Callable, Iterator
from contextlib import contextmanager, suppress
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sparsekit.errors import UserError
from sparsekit.grid.spec import (
    PRETRAIN_DIR,
    BenchSpec,
    GridSpec,
    RowSpec,
    check_grid_owned,
    check_spec,
)
from sparsekit.recipe import Recipe
from sparsekit.recipe.load import (
    apply_overrides,
    deep_merge,
    file_state,
    flatten,
    parse_override,
    read_toml,
    resolve_chain,
    toml_value,
)
from sparsekit.recipe.schema import recipe_from_table, setter_of
from sparsekit.recipe.validate import build, to_table
from sparsekit.sparsity.strategy import StrategyConfig
from sparsekit.train.build import check_builds


@dataclass(frozen=True)
class Run:
    """One row at one seed: what to train, evaluate and bench.

    Attributes:
        id: `<row>-s<seed>`, the run folder's name and the key in results.jsonl.
        row: the row's name; `row_index` its position in the grid.
        seed: the recipe seed of this run.
        recipe: the fine-tuning recipe (`train.init` is the pre-trained checkpoint).
        bench: the row's bench recipe; `dense_bench` the dense one timed beside it.
        overrides: the row's own keys as `key=value`, valued as this run trains (`--set`
            applied), for `--list` and results.jsonl.
        strategy: the run's resolved `[strategy]` table.
        reference: whether this is the grid's reference row.
        note: the row's note.
        config_sha: hash of everything that defines the run's numbers (paths excluded), so
            results of the same run from two machines can be told apart from different runs.
    """

    id: str
    row: str
    row_index: int
    seed: int
    recipe: Recipe
    bench: Recipe
    dense_bench: Recipe
    overrides: tuple[str, ...]
    strategy: dict[str, Any]
    reference: bool
    note: str
    config_sha: str


@dataclass
class Grid:
    """A grid file read and checked: its spec, where it lives, and the runs it expands to."""

    spec: GridSpec
    path: Path
    runs: list[Run]
    pretrain_checkpoint: Path | None
    pretrain_recipe: Recipe | None

    @property
    def name(self) -> str:
        return self.spec.name or self.path.stem


@contextmanager
def named_in_grid(what: str, file: str, key: str) -> Iterator[None]:
    """Re-raise a recipe's `UserError` as the grid's: `what` names the row or recipe, the key
    is the grid's `key` followed by the recipe's."""
    try:
        yield
    except UserError as err:
        raise UserError(
            f"{what} {err.message}", file=file, key=".".join(p for p in (key, err.key) if p)
        ) from None


def load_grid(
    path: str | Path, overrides: list[str] | tuple[str, ...] = (), out: Path | None = None
) -> Grid:
    """Read and validate a grid file and every run it expands to, before any work starts.

    Args:
        path: the grid TOML file.
        overrides: `--set` overrides applied to every run's recipe (and the pre-training).
        out: the output folder (where the pre-training goes when it has to be trained).
    """
    path = Path(path)
    file = str(path)
    for text in overrides:  # a malformed one is the command line's, not the first recipe's
        parse_override(text)
    spec = build(GridSpec, read_toml(path), file=file)
    check_spec(spec, file)
    check_grid_owned(spec, file, overrides)
    here = path.resolve().parent
    checkpoint = _path(here, spec.pretrain.checkpoint) if spec.pretrain.checkpoint else None
    pretrain_recipe = None
    if checkpoint is None or file_state(checkpoint) != "file":
        if not spec.pretrain.recipe:
            why = ""
            if checkpoint is not None:
                why = f"checkpoint {spec.pretrain.checkpoint!r} {file_state(checkpoint)}; "
            raise UserError(
                f"{why}give pretrain.checkpoint (an existing file) or pretrain.recipe (a dense "
                "recipe trained once into DIR/pretrain/)",
                file=file,
                key="pretrain",
            )
        pretrain_recipe = load_part(
            here,
            spec.pretrain.recipe,
            [("set", spec.set), ("pretrain.set", spec.pretrain.set)],
            list(overrides),
            file,
            "pretrain.recipe",
        )
        checkpoint = None
    init = checkpoint or (out or Path("DIR")).resolve() / PRETRAIN_DIR / "final.pt"
    runs = expand(spec, here, file, list(overrides), init)
    return Grid(spec, path, runs, checkpoint, pretrain_recipe)


def expand(spec: GridSpec, here: Path, file: str, overrides: list[str], init: Path) -> list[Run]:
    """Every row at every seed, in row-major order, each recipe validated."""
    dense_bench = load_bench(here, spec.bench.recipe, {"name": "dense"}, spec, file, "bench")
    runs = []
    for i, row in enumerate(spec.rows):
        key = f"rows[{i}]"
        recipes = [
            row_recipe(spec, row, here, file, key, overrides, seed, f"{row.name}-s{seed}", init)
            for seed in spec.seeds
        ]
        strategy = to_table(recipes[0].strategy)  # seeds do not change a strategy
        bench = row_bench(spec, row, here, file, key, strategy["name"], overrides)
        # What only the detector refuses is named where it is written, as the recipe check
        # names a value: the command line's --set, the row's set, else the row.
        for recipe, what in ((recipes[0], ""), (bench, ", its bench recipe")):
            try:
                check_builds(recipe)
            except UserError as err:
                sources = row_sources(spec, row, key, bench=bool(what))
                raise _blamed(
                    err, f"(row {row.name!r}{what})", file, key, overrides, sources
                ) from None
        for seed, recipe in zip(spec.seeds, recipes, strict=True):
            runs.append(
                Run(
                    id=recipe.name,
                    row=row.name,
                    row_index=i,
                    seed=seed,
                    recipe=recipe,
                    bench=bench,
                    dense_bench=dense_bench,
                    overrides=tuple(row_overrides(row, to_table(recipe))),
                    strategy=strategy,
                    reference=False,
                    note=row.note,
                    config_sha=config_sha(recipe, bench, dense_bench, spec.bench),
                )
            )
    check_distinct_rows(runs, file)
    # The reference: the row named, else the first that trains dense (whether its strategy
    # comes from the row's keys or from its recipe).
    reference = spec.reference or next(
        (r.row for r in runs if r.recipe.strategy.name == "dense"), ""
    )
    runs = [dataclasses.replace(r, reference=r.row == reference) for r in runs]
    return runs


def check_distinct_rows(runs: list[Run], file: str) -> None:
    """Refuse two rows that resolve to the same training recipe (their names aside): the grid
    would train the same run twice under two labels (a bench recipe of its own does not make a
    row another run). Repeating a row is what `seeds` is for, and every row runs at the same
    seeds, so one seed decides."""
    seen: dict[str, Run] = {}
    for run in runs:
        if run.seed != runs[0].seed:
            continue
        first = seen.setdefault(computed(run.recipe), run)
        if first is not run:
            raise UserError(
                f"rows {first.row!r} and {run.row!r} resolve to the same settings (the same "
                "training recipe, --set included), so the grid would train the same run twice; "
                "change or drop one, and repeat a row through seeds (e.g. seeds = [0, 1, 2])",
                file=file,
                key=f"rows[{run.row_index}]",
            )


def anonymous(recipe: Recipe) -> str:
    """The resolved recipe without its name: what it computes, not what it is called."""
    return dataclasses.replace(recipe, name="").to_toml()


def computed(recipe: Recipe) -> str:
    """`anonymous`, and the dense strategy's table as its name alone: dense takes the keys
    every thinning strategy shares (`tkr`, sites, warm-up) and ignores them
    (`plugins/dense.py`), so two dense rows that differ only there train the same run."""
    if recipe.strategy.name == "dense":
        recipe = dataclasses.replace(recipe, strategy=StrategyConfig(name="dense"))
    return anonymous(recipe)


def row_recipe(
    spec: GridSpec,
    row: RowSpec,
    here: Path,
    file: str,
    key: str,
    overrides: list[str],
    seed: int,
    run_id: str,
    init: Path,
) -> Recipe:
    """The fine-tuning recipe of one row at one seed: the row's recipe (or the grid's), the
    grid's `set`, the row's strategy and fine-tuning keys and `set`, then `--set`; the seed,
    the name and `train.init` come last so that nothing can undo the grid's structure."""
    source = _existing(
        here, row.recipe or spec.recipe, file, f"{key}.recipe" if row.recipe else "recipe"
    )
    what = f"(row {row.name!r}, recipe {source.name})"
    with named_in_grid(what, file, key):
        data = apply_overrides(resolve_chain(source), spec.set)
    later = [*row.set, *overrides]
    check_set_reaches(data, row.strategy, f"row {row.name!r}", spec.set, later, file, "set")
    with named_in_grid(what, file, key):
        data = merge_strategy(data, row.strategy)
        train = deep_merge(deep_merge(data.get("train", {}), spec.finetune), row.finetune)
        data["train"] = train
        data = apply_overrides(data, [*row.set, *overrides])
        data["train"] = {**data.get("train", {}), "init": str(init)}
        data.update(seed=seed, name=run_id)
    try:
        return recipe_from_table(data, file=str(source))
    except UserError as err:
        raise _blamed(err, what, file, key, overrides, row_sources(spec, row, key)) from None


def check_set_reaches(
    data: dict[str, Any],
    strategy: dict[str, Any],
    label: str,
    texts: list[str],
    later: list[str] | tuple[str, ...],
    file: str,
    key: str,
) -> None:
    """Refuse an entry of the grid's `key` (`set`, `bench.set`: `texts`, applied to `data`)
    of a `[strategy]` key that a row's `strategy` naming another strategy drops: its table
    replaces the recipe's (`merge_strategy`), so the value would reach the other rows and not
    this one, without a word. A key the row's strategy or a `later` entry (the row's `set`,
    `--set`) writes again is not dropped; a dense row is let through: dense takes the shared
    keys and ignores them."""
    current = data.get("strategy", {})
    if not isinstance(current, dict):
        return  # refused when the recipe is validated
    name = strategy.get("name", current.get("name", "dense"))
    if not strategy or name == current.get("name", "dense") or name == "dense":
        return
    written = set(flatten(strategy))
    for text in texts:
        try:
            keys, value = parse_override(text)
        except UserError:  # named with its row where the recipe is built
            continue
        if keys[0] != "strategy":
            continue
        target = ".".join(keys[1:])
        items = (
            {f"{target}.{k}" if target else k: v for k, v in flatten(value).items()}
            if isinstance(value, dict)
            else {target: value}
        )
        dropped = {
            k: v
            for k, v in items.items()
            if k and k not in written and setter_of(f"strategy.{k}", later) is None
        }
        if dropped:
            k, v = next(iter(dropped.items()))
            raise UserError(
                f"{text!r} does not reach {label}, whose strategy {name!r} replaces the "
                f"[strategy] table it sets; write {k} = {toml_value(v)} in the row's strategy, "
                f"or give --set strategy.{k}={toml_value(v)} for every run",
                file=file,
                key=key,
            )


def row_sources(
    spec: GridSpec, row: RowSpec, key: str, bench: bool = False
) -> list[tuple[str, list[str], Callable[[str], bool]]]:
    """The `set` entries of the grid that reach a row's training (or, with `bench`, its bench)
    recipe, latest applied first, each with whether a later table of the grid (the row's
    `strategy`, the `finetune` tables) overrides a key it sets; `_blamed` takes them."""
    written = {f"strategy.{k}": v for k, v in flatten(row.strategy).items()}
    if bench:
        return [
            (f"{key}.set", row.set, _never),
            ("bench.set", spec.bench.set, written.__contains__),
        ]
    written.update((f"train.{k}", v) for k, v in flatten({**spec.finetune, **row.finetune}).items())
    return [(f"{key}.set", row.set, _never), ("set", spec.set, written.__contains__)]


def _blamed(
    err: UserError,
    what: str,
    file: str,
    key: str,
    overrides: list[str],
    sources: list[tuple[str, list[str], Callable[[str], bool]]],
) -> UserError:
    """A run recipe's error named where its value came from, as `sparsekit check` names a
    `--set`: the command line's `--set` if it wrote the key, else the first of `sources`
    (`(grid key, its set entries, whether a later table of the grid overrides the key)`,
    latest applied first) that wrote it, else `key` (the row or recipe the grid names)."""
    message = f"{what} {err.message}"
    setter = setter_of(err.key, overrides)
    if setter is not None:
        return UserError(message, file=f"{file} (--set {setter})", key=err.key)
    for where, texts, overridden in sources:
        setter = setter_of(err.key, texts)
        if setter is not None and not overridden(err.key or ""):
            return UserError(f"{setter!r}: {err.key}: {message}", file=file, key=where)
    return UserError(message, file=file, key=".".join(p for p in (key, err.key) if p))


def row_bench(
    spec: GridSpec,
    row: RowSpec,
    here: Path,
    file: str,
    key: str,
    trains: str,
    overrides: list[str] | tuple[str, ...] = (),
) -> Recipe:
    """The row's bench recipe: its `bench_recipe` or the grid's, with the row's own strategy
    keys over it (not the resolved tiny table: token sites differ between presets), then the
    `strategy.*` entries of the row's `set` and of `--set`, in that order, as over its training
    recipe (else `--set strategy.tkr=0.3` trained at 0.3 and timed at the row's own ratio).
    It must time the strategy the row trains."""
    source = row.bench_recipe or spec.bench.recipe
    where = f"{key}.bench_recipe" if row.bench_recipe else key
    later = [t for t in [*row.set, *overrides] if parse_override(t)[0][0] == "strategy"]
    bench = load_bench(here, source, row.strategy, spec, file, where, later, row=row.name)
    if bench.strategy.name != trains:
        raise UserError(
            f"(row {row.name!r}) the bench recipe times {bench.strategy.name!r} but the row "
            f"trains {trains!r}; give the row a bench_recipe or strategy.name",
            file=file,
            key=where,
        )
    return dataclasses.replace(bench, name=row.name)


def load_bench(
    here: Path,
    recipe: str,
    strategy: dict[str, Any],
    spec: GridSpec,
    file: str,
    key: str,
    later: list[str] | tuple[str, ...] = (),
    row: str = "",
) -> Recipe:
    """A bench recipe: the file with the bench `set`, a row's strategy keys and then the
    `later` overrides (the row's and the command line's `strategy.*` ones) over it; `row`
    names the row whose bench it is (none for the dense one)."""
    source = _existing(here, recipe, file, key if key.endswith("recipe") else "bench.recipe")
    with named_in_grid(f"(bench recipe {source.name})", file, key):
        data = apply_overrides(resolve_chain(source), spec.bench.set)
    if row:
        label, texts = f"row {row!r}", spec.bench.set
        check_set_reaches(data, strategy, label, texts, later, file, "bench.set")
    with named_in_grid(f"(bench recipe {source.name})", file, key):
        data = merge_strategy(data, strategy)
        data = apply_overrides(data, list(later))
        return recipe_from_table(data, file=str(source))


def load_part(
    here: Path,
    recipe: str,
    sets: list[tuple[str, list[str]]],
    overrides: list[str],
    file: str,
    key: str,
) -> Recipe:
    """A recipe named by the grid with the grid's `sets` (`(grid key, entries)`, in the order
    applied) and then `--set` over it; an error names the grid key (or `--set`) that wrote
    the bad value."""
    source = _existing(here, recipe, file, key)
    what = f"(recipe {source.name})"
    with named_in_grid(what, file, key):
        texts = [text for _, entries in sets for text in entries]
        data = apply_overrides(resolve_chain(source), [*texts, *overrides])
    try:
        return recipe_from_table(data, file=str(source))
    except UserError as err:
        latest_first: list[tuple[str, list[str], Callable[[str], bool]]] = [
            (where, entries, _never) for where, entries in reversed(sets)
        ]
        raise _blamed(err, what, file, key, overrides, latest_first) from None


def _never(key: str) -> bool:
    return False


def merge_strategy(data: dict[str, Any], strategy: dict[str, Any]) -> dict[str, Any]:
    """`strategy` over the recipe's `[strategy]`: another strategy's name starts a fresh table
    (the old one's keys would not be valid for it); the same name merges key by key."""
    if not strategy:
        return data
    current = data.get("strategy", {})
    same = isinstance(current, dict) and strategy.get("name", current.get("name", "dense")) == (
        current.get("name", "dense")
    )
    return {**data, "strategy": deep_merge(current, strategy) if same else dict(strategy)}


def row_overrides(row: RowSpec, resolved: dict[str, Any] | None = None) -> list[str]:
    """The row's own changes, spelt like `--set` (what `--list` and the tables show): each key
    the row writes once, in the order it first writes it. With `resolved` (the run's recipe
    as a table) each shows the value the run trains with, so that a key a later layer
    replaces (the row's `set` over its `finetune`, `--set` over both) does not show the
    row's stale value."""
    items = [f"recipe={toml_value(row.recipe)}"] if row.recipe else []
    written: dict[str, Any] = {f"strategy.{k}": v for k, v in flatten(row.strategy).items()}
    written.update((f"train.{k}", v) for k, v in flatten(row.finetune).items())
    for text in row.set:
        keys, value = parse_override(text)
        target = ".".join(keys)
        for k, v in flatten(value).items() if isinstance(value, dict) else [("", value)]:
            written[f"{target}.{k}" if k else target] = v
    for key, value in written.items():
        if resolved is not None:
            value = _lookup(resolved, key, value)
        items.append(f"{key}={toml_value(value)}")
    return items


def _lookup(table: dict[str, Any], key: str, default: Any) -> Any:
    """The value at dotted `key` in a nested table, else `default`."""
    node: Any = table
    for part in key.split("."):
        if not isinstance(node, dict) or part not in node:
            return default
        node = node[part]
    return node


def config_sha(recipe: Recipe, bench: Recipe, dense: Recipe, timing: BenchSpec) -> str:
    """A short hash of the run's resolved recipes and timing settings, machine-local paths
    left out (the checkpoint and scene-cache paths differ between machines, the run does not)."""
    portable = dataclasses.replace(
        recipe,
        train=dataclasses.replace(recipe.train, init=""),
        data=dataclasses.replace(recipe.data, cache_dir=""),
    )
    text = "\n".join(
        [
            portable.to_toml(),
            bench.to_toml(),
            dense.to_toml(),
            # The device only where it is not the CPU: the hashes of grids timed before it was
            # a key stay as they were.
            json.dumps(
                [timing.repeats, timing.warmup, timing.threads]
                + ([timing.device] if timing.device != "cpu" else [])
            ),
        ]
    )
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _path(here: Path, value: str) -> Path:
    """`value` against the grid's folder, `~` expanded and symlinks resolved where they can be
    (a `~user` this machine lacks, or a symlink loop, stays as written for the error to name)."""
    p = Path(value)
    with suppress(RuntimeError):
        p = p.expanduser()
    p = p if p.is_absolute() else here / p
    try:
        return p.resolve()
    except (OSError, RuntimeError):  # Python 3.11 raises RuntimeError at a symlink loop
        return p


def _existing(here: Path, value: str, file: str, key: str) -> Path:
    p = _path(here, value)
    what = file_state(p)
    if what != "file":
        raise UserError(
            f"file {value!r} {what} (looked at {p}); give the path of a file relative to the "
            "grid file",
            file=file,
            key=key,
        )
    return p
