"""One row's recipes, from the recipe files a grid names with the grid's tables laid over them
(`set`, the row's `strategy`, `finetune` and `set`, then `--set`): a row's training and bench
recipes, the dense bench recipe and the pre-training's; an error names the table of the grid
(or the `--set`) that wrote the bad value."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterator
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import Any

from sparsekit.errors import UserError
from sparsekit.grid.spec import GridSpec, RowSpec
from sparsekit.recipe import Recipe
from sparsekit.recipe.load import (
    apply_overrides,
    deep_merge,
    file_state,
    flatten,
    parse_override,
    resolve_chain,
    toml_value,
)
from sparsekit.recipe.schema import recipe_from_table, setter_of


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
        raise blamed(err, what, file, key, overrides, row_sources(spec, row, key)) from None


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
    `strategy`, the `finetune` tables) overrides a key it sets; `blamed` takes them."""
    written = {f"strategy.{k}": v for k, v in flatten(row.strategy).items()}
    if bench:
        return [
            (f"{key}.set", row.set, _never),
            ("bench.set", spec.bench.set, written.__contains__),
        ]
    written.update((f"train.{k}", v) for k, v in flatten({**spec.finetune, **row.finetune}).items())
    return [(f"{key}.set", row.set, _never), ("set", spec.set, written.__contains__)]


def blamed(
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
        raise blamed(err, what, file, key, overrides, latest_first) from None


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


def resolve_path(here: Path, value: str) -> Path:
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
    p = resolve_path(here, value)
    what = file_state(p)
    if what != "file":
        raise UserError(
            f"file {value!r} {what} (looked at {p}); give the path of a file relative to the "
            "grid file",
            file=file,
            key=key,
        )
    return p
