"""The grid file format: a base recipe, explicit rows, seeds, and how to pre-train, fine-tune
and bench. `expand` turns a checked spec into runs."""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Any

from sparsekit.bench.measure import ROUNDS_MAX
from sparsekit.errors import UserError
from sparsekit.recipe.load import flatten, parse_override
from sparsekit.recipe.schema import SEED_MAX, check_label, check_seed
from sparsekit.recipe.validate import build
from sparsekit.train.config import CHECKPOINT_KEYS, DEVICE_NAME, PROCESS_MAX, TrainConfig

ROW_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")
# A run's folder is `ROW-sSEED`: the row's name leaves room for the longest seed within the 255
# bytes a file name may have (a longer one failed to make the folder, after the pre-training).
ROW_NAME_MAX = 255 - len(f"-s{SEED_MAX}")
PRETRAIN_DIR = "pretrain"
# Recipe keys the grid sets in every run itself, last (`rows.row_recipe`), so that a row's
# value would be silently replaced: what the key is set from, and how to change it.
_FINE_TUNED = (
    "each fine-tunes from the pre-trained checkpoint (and backbone_init goes unread); give "
    "the weights as pretrain.checkpoint"
)
GRID_OWNED = {
    **{f"train.{key}": _FINE_TUNED for key in CHECKPOINT_KEYS},
    "seed": "each takes one of the grid's seeds; list them there, e.g. seeds = [0, 1]",
    "name": "each is named ROW-sSEED; rename the row instead",
}


@dataclass
class PretrainSpec:
    """`[pretrain]`: the dense checkpoint every row fine-tunes from.

    Attributes:
        checkpoint: a dense checkpoint, used when the file exists (relative to the grid file).
        recipe: otherwise this dense recipe is trained once into `DIR/pretrain/` (resumable).
        set: overrides of the pre-training recipe (`key.path=value`), after the grid's `set`.
    """

    checkpoint: str = ""
    recipe: str = ""
    set: list[str] = field(default_factory=list)


@dataclass
class BenchSpec:
    """`[bench]`: timing each row on the benchmark preset, interleaved with dense.

    Attributes:
        recipe: the benchmark recipe; a row's bench recipe is this one with the row's
            `[strategy]`, and dense is this one with `strategy.name = "dense"`.
        set: overrides of every bench recipe.
        repeats: timed interleaved rounds.
        warmup: untimed rounds first. A grid times in the process that has just trained
            and evaluated, whose first forwards of the large benchmark model run slow (the
            allocator still growing): with 1 round the demo's first (dense) row measured
            3926 ms against 1733 with 3, its later rows normally.
        threads: torch threads while timing (0: leave as is).
        device: where timing runs, `cpu` or `cuda` (`cuda:N`); a grid on a GPU machine times
            its rows there, as the paper does. The rows' training device is their recipes'
            `train.device`.
        seeds: time only the runs of these seeds (empty: every run). Timing uses random
            weights, so it does not depend on the seed; timing one seed per row saves the
            bench time of the others (their speed cells then come from the timed seeds).
    """

    recipe: str = ""
    set: list[str] = field(default_factory=list)
    repeats: int = 5
    warmup: int = 3
    threads: int = 0
    device: str = "cpu"
    seeds: list[int] = field(default_factory=list)

    def validate(self) -> None:
        if not DEVICE_NAME.fullmatch(self.device):
            raise ValueError(f"device: {self.device!r} is no device; use cpu, cuda or cuda:N")
        if self.repeats < 1:
            raise ValueError(f"repeats: {self.repeats} is below 1; use e.g. 5")
        for key in ("warmup", "threads"):
            if getattr(self, key) < 0:
                raise ValueError(f"{key}: {getattr(self, key)} is negative; use 0 or more")
        for key in ("repeats", "warmup"):
            if getattr(self, key) > ROUNDS_MAX:
                raise ValueError(
                    f"{key}: {getattr(self, key)} rounds are too many; use at most {ROUNDS_MAX}"
                )
        if self.threads > PROCESS_MAX:
            raise ValueError(
                f"threads: {self.threads} is too many; use 0 (torch's choice) to {PROCESS_MAX}"
            )


@dataclass
class LaunchSpec:
    """`[launch]`: how each row's training runs.

    Attributes:
        nproc_per_node: above 1, each row trains under
            `torchrun --standalone --nproc_per_node N -m sparsekit train` (DDP).
    """

    nproc_per_node: int = 1

    def validate(self) -> None:
        if not 1 <= self.nproc_per_node <= PROCESS_MAX:
            raise ValueError(
                f"nproc_per_node: {self.nproc_per_node} is outside [1, {PROCESS_MAX}]; use 1 or "
                "the processes each row trains with"
            )


@dataclass
class RowSpec:
    """One `[[rows]]` entry: a named configuration, explicit (strategy and TKR paired).

    Attributes:
        name: the row's label in tables, plots and run ids.
        recipe: a recipe file that replaces the grid's `recipe` for this row.
        strategy: the run's `[strategy]` keys. Naming another strategy than the recipe's
            replaces its `[strategy]` table; the same one merges key by key.
        finetune: `[train]` keys of this row, over the grid's `[finetune]`.
        set: further `key.path=value` overrides of this row's recipe.
        bench_recipe: the row's bench recipe instead of `[bench] recipe`; the row's
            `strategy` keys go over either (the row's `recipe` does not: token sites of the
            tiny and the benchmark presets differ).
        note: free text shown in the tables (e.g. "v1: flat schedule").
    """

    name: str = ""
    recipe: str = ""
    strategy: dict[str, Any] = field(default_factory=dict)
    finetune: dict[str, Any] = field(default_factory=dict)
    set: list[str] = field(default_factory=list)
    bench_recipe: str = ""
    note: str = ""

    def validate(self) -> None:
        if not ROW_NAME.fullmatch(self.name):  # fullmatch: `$` lets a final newline through
            raise ValueError(
                f"name: {self.name!r} is not a run-folder name; use letters, digits, '.', '_' "
                "or '-', e.g. 'store3d-0.5'"
            )
        if len(self.name) > ROW_NAME_MAX:
            raise ValueError(
                f"name: {self.name[:20]!r}... is {len(self.name)} characters long, too long for "
                f"its runs' folder names (NAME-sSEED); use at most {ROW_NAME_MAX}"
            )


@dataclass
class GridSpec:
    """A validated grid file; paths are relative to it.

    Attributes:
        recipe: the recipe every row starts from (the tiny preset, typically dense).
        rows: the explicit rows, in table order.
        name: a label (defaults to the file's stem).
        seeds: each row runs once per seed (the recipe's `seed`).
        set: overrides of every run's recipe and of the pre-training recipe.
        reference: the row relative changes refer to (default: the first dense); speed-ups are
            always against the dense timed in the same bench call.
        finetune: `[train]` keys of every row (steps, lr, warm-up).
        pretrain: the shared dense pre-training.
        bench: timing on the benchmark preset.
        launch: how training runs (one process or torchrun).
    """

    recipe: str = ""
    rows: list[RowSpec] = field(default_factory=list)
    name: str = ""
    seeds: list[int] = field(default_factory=lambda: [0])
    set: list[str] = field(default_factory=list)
    reference: str = ""
    finetune: dict[str, Any] = field(default_factory=dict)
    pretrain: PretrainSpec = field(default_factory=PretrainSpec)
    bench: BenchSpec = field(default_factory=BenchSpec)
    launch: LaunchSpec = field(default_factory=LaunchSpec)


def check_spec(spec: GridSpec, file: str) -> None:
    """What `build` cannot check: required keys, duplicates, the reference row."""
    if not spec.recipe:
        raise UserError(
            "required key is missing; name the recipe every row starts from",
            file=file,
            key="recipe",
        )
    if not spec.rows:
        raise UserError(
            "no rows; add [[rows]] tables with a name and a strategy", file=file, key="rows"
        )
    if not spec.bench.recipe:
        raise UserError(
            "required key is missing; name the benchmark recipe (e.g. recipes/bench/dense.toml)",
            file=file,
            key="bench.recipe",
        )
    check_label(spec.name, file=file, key="name")
    if not spec.seeds:
        raise UserError("empty; give at least one seed, e.g. [0]", file=file, key="seeds")
    for i, seed in enumerate(spec.seeds):
        check_seed(seed, file=file, key=f"seeds[{i}]")
    if len(set(spec.seeds)) != len(spec.seeds):
        raise UserError(f"{spec.seeds} repeats a seed; give each once", file=file, key="seeds")
    if len(set(spec.bench.seeds)) != len(spec.bench.seeds):  # [0, 0] for [0, 1]: one timed
        raise UserError(
            f"{spec.bench.seeds} repeats a seed; give each once", file=file, key="bench.seeds"
        )
    unknown = sorted(set(spec.bench.seeds) - set(spec.seeds))
    if unknown:
        raise UserError(
            f"{unknown} not in seeds {spec.seeds}; time some of the grid's seeds",
            file=file,
            key="bench.seeds",
        )
    seen: dict[str, int] = {}
    for i, row in enumerate(spec.rows):
        if row.name in seen:
            raise UserError(
                f"duplicate row name {row.name!r} (also rows[{seen[row.name]}]); give each row "
                "its own name",
                file=file,
                key=f"rows[{i}].name",
            )
        seen[row.name] = i
    if spec.reference and spec.reference not in seen:
        raise UserError(
            f"{spec.reference!r} is not a row; valid rows: {', '.join(seen)}",
            file=file,
            key="reference",
        )
    try:
        build(TrainConfig, spec.finetune, file=file, prefix="finetune")
        for i, row in enumerate(spec.rows):
            build(TrainConfig, row.finetune, file=file, prefix=f"rows[{i}].finetune")
    except UserError as err:
        raise UserError(err.message, file=file, key=err.key) from None


def check_grid_owned(
    spec: GridSpec, file: str, overrides: list[str] | tuple[str, ...] = ()
) -> None:
    """Refuse a row's (or every row's) value for a key the grid sets itself (`GRID_OWNED`):
    it would be replaced without a word, and still be listed among the row's changes."""
    tables = [("finetune", spec.finetune)]
    tables += [(f"rows[{i}].finetune", row.finetune) for i, row in enumerate(spec.rows)]
    for where, table in tables:
        for key in CHECKPOINT_KEYS:
            if key in table:
                raise UserError(
                    f"{table[key]!r} for train.{key}, which the grid sets in every run itself: "
                    f"{GRID_OWNED[f'train.{key}']}",
                    file=file,
                    key=f"{where}.{key}",
                )
    # The grid's own `set` and --set reach the pre-training too, whose checkpoint keys count.
    run_keys: tuple[str, ...] = ("seed", "name")
    sets = [("set", spec.set, run_keys), ("--set", list(overrides), run_keys)]
    sets += [(f"rows[{i}].set", row.set, tuple(GRID_OWNED)) for i, row in enumerate(spec.rows)]
    for where, texts, owned in sets:
        for text in texts:
            try:
                keys, value = parse_override(text)
            except UserError:  # named with its row where the recipe is built
                continue
            target = ".".join(keys)
            paths = [f"{target}.{k}" for k in flatten(value)] if isinstance(value, dict) else []
            hit = next((k for k in [target, *paths] if k in owned), None)
            if hit is not None:
                raise UserError(
                    f"{text!r} sets {hit}, which the grid sets in every run itself: "
                    f"{GRID_OWNED[hit]}",
                    file="--set" if where == "--set" else file,
                    key=None if where == "--set" else where,
                )
