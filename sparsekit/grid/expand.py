"""A grid expanded into runs: every row at every seed as a full recipe and a bench recipe,
validated before any work starts, so a typo in the last row fails in a second, not after the
first hour of training. The recipes themselves are laid out in `sparsekit.grid.rows`."""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sparsekit.errors import UserError
from sparsekit.grid.rows import (
    blamed,
    load_bench,
    load_part,
    resolve_path,
    row_bench,
    row_overrides,
    row_recipe,
    row_sources,
)
from sparsekit.grid.spec import (
    PRETRAIN_DIR,
    BenchSpec,
    GridSpec,
    check_grid_owned,
    check_spec,
)
from sparsekit.recipe import Recipe
from sparsekit.recipe.load import file_state, parse_override, read_toml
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
    checkpoint = resolve_path(here, spec.pretrain.checkpoint) if spec.pretrain.checkpoint else None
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
                raise blamed(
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
