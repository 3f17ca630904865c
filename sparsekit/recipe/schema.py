"""The recipe: one TOML file (with its base chain) that fixes everything a run does."""

from __future__ import annotations

import re
import unicodedata
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import tomli_w

from sparsekit import registry
from sparsekit.atomic import atomic_write_text
from sparsekit.data.cameras import CAMERA_NAMES
from sparsekit.data.config import DataConfig, check_version_name
from sparsekit.errors import UserError
from sparsekit.model.config import PRESETS, DetectorConfig
from sparsekit.recipe.load import (
    apply_overrides,
    deep_merge,
    file_setting,
    parse_override,
    resolve_chain,
)
from sparsekit.recipe.validate import _unknown, build, to_table, toml_key
from sparsekit.sparsity.plan import SparseConfig
from sparsekit.sparsity.strategy import StrategyConfig
from sparsekit.train.config import CHECKPOINT_KEYS, TrainConfig


@dataclass
class Recipe:
    """A validated recipe.

    Attributes:
        name: a label for tables and plots (defaults to the file's stem).
        seed: seeds data order, initialisation and random routing.
        strategy: the `[strategy]` table, validated by the named strategy's own config class.
        model: the `[model]` table; `preset = "tiny" | "vit-b" | "vit-l"` fills every key of
            the preset first, and the table's other keys override it.
        data: the `[data]` table.
        train: the `[train]` table.
        source: the file the recipe was read from (not a TOML key).
        overrides: the `--set` arguments `load_recipe` applied (not a TOML key); None for a
            recipe built otherwise (a grid's run, which names its own sources).
    """

    name: str = ""
    seed: int = 0
    strategy: StrategyConfig = field(default_factory=StrategyConfig)
    model: DetectorConfig = field(default_factory=DetectorConfig)
    data: DataConfig = field(default_factory=DataConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    source: str = ""
    overrides: tuple[str, ...] | None = None

    def to_toml(self) -> str:
        """The fully resolved recipe as TOML."""
        table = to_table(self)
        table.pop("source", None)
        table.pop("overrides", None)
        return _inline_arrays(tomli_w.dumps(table))

    def write(self, path: Path) -> None:
        """Write the resolved recipe atomically to `path`."""
        atomic_write_text(path, self.to_toml())

    def named_where_written(self, err: UserError) -> UserError:
        """`err`, about a value of this recipe that only building the detector refuses (a
        site beyond its layers), naming where the value is written, as `load_recipe` names
        what it refuses: the `--set` that wrote its key, or the base file that holds it."""
        if self.overrides is None or not self.source or err.file != self.source:
            return err
        return where_written(err, self.source, self.overrides) or err

    def resolve_path(self, value: str) -> Path:
        """A path written in the recipe, relative to the recipe's file."""
        p = Path(value).expanduser()
        return p if p.is_absolute() or not self.source else Path(self.source).parent / p


# Top-level tables other than [strategy], and the dataclass each is validated into.
SECTIONS: dict[str, type] = {"model": DetectorConfig, "data": DataConfig, "train": TrainConfig}

# Seeds feed numpy's SeedSequence (non-negative only) and torch generators after scaling
# (`seed * 7919 + ...` must stay below 2^64), so they are kept to 32 bits.
SEED_MAX = 2**32 - 1


def recipe_from_table(data: dict[str, Any], *, file: str) -> Recipe:
    """Validate a resolved recipe table completely: every key, type and range."""
    known = {"name", "seed", "strategy", *SECTIONS}
    for key in data:
        if key not in known:
            raise UserError(_unknown(key, sorted(known)), file=file, key=toml_key(key))
    values: dict[str, Any] = {}
    for key in ("name", "seed"):
        if key in data:
            expected = str if key == "name" else int
            if not isinstance(data[key], expected) or isinstance(data[key], bool):
                kind = "a string" if expected is str else "an integer"
                raise UserError(f"got {data[key]!r}; expected {kind}", file=file, key=key)
            if key == "name" and not data[key].strip():
                raise UserError(
                    f"{data[key]!r} is empty; give the run a label, or leave name out for the "
                    "file's stem",
                    file=file,
                    key=key,
                )
            values[key] = data[key]
    values.setdefault("name", Path(file).stem)
    check_label(values["name"], file=file, key="name")
    values["strategy"] = strategy_config(data.get("strategy", {}), file=file)
    tables = dict(data)
    tables["model"] = model_table(data.get("model", {}), file=file)
    values["model"] = build(DetectorConfig, tables["model"], file=file, prefix="model")
    data_table = tables.get("data", {})
    if isinstance(data_table, dict):
        # The images are the size the model takes unless the data table says otherwise.
        h, w = values["model"].image_size
        data_table = {"image_height": h, "image_width": w, **data_table}
    for key, cls in SECTIONS.items():
        if key != "model":
            values[key] = build(
                cls, data_table if key == "data" else tables.get(key, {}), file=file, prefix=key
            )
    check_consistency(values["model"], values["data"], file=file)
    check_version_name(values["data"].nuscenes_version, file=file)
    check_sites(values["strategy"], values["model"], file=file)
    check_seed(values.get("seed", 0), file=file, key="seed")
    check_seed(values["data"].seed, file=file, key="data.seed")
    recipe = Recipe(**values, source=file)
    for key in CHECKPOINT_KEYS:
        if not getattr(recipe.train, key):
            continue
        # Written out absolute, so the resolved recipe in a run folder still finds it.
        path = recipe.resolve_path(getattr(recipe.train, key))
        try:
            path = path.resolve()
        except (OSError, RuntimeError):  # a symlink loop: left for loading it to name
            path = path.absolute()
        setattr(recipe.train, key, str(path))
    if recipe.data.nuscenes_root:
        # As mmdet3d's data_root: from the working directory (not the recipe's folder), and
        # written out absolute, so a run folder's recipe.toml reads the data from anywhere (a
        # `~user` this machine does not know was refused by `DataConfig.validate`).
        root = Path(recipe.data.nuscenes_root).expanduser()
        recipe.data.nuscenes_root = str(root.absolute())
    return recipe


def model_table(table: Any, *, file: str) -> Any:
    """The `[model]` table with its `preset` (if any) expanded underneath the explicit keys."""
    if not isinstance(table, dict) or "preset" not in table:
        return table
    table = dict(table)
    preset = table.pop("preset")
    if preset not in PRESETS:
        raise UserError(
            f"unknown preset {preset!r}; valid presets: {', '.join(PRESETS)}",
            file=file,
            key="model.preset",
        )
    return deep_merge(to_table(DetectorConfig.preset(preset)), table)


def check_consistency(model: DetectorConfig, data: DataConfig, *, file: str) -> None:
    """Keys of different tables that must agree."""
    if model.views != len(CAMERA_NAMES):
        raise UserError(
            f"{model.views} differs from the {len(CAMERA_NAMES)} cameras of every sample (the "
            f"synthetic and the nuScenes rig alike); use {len(CAMERA_NAMES)}",
            file=file,
            key="model.views",
        )
    size = (data.image_height, data.image_width)
    if tuple(model.image_size) != size:
        raise UserError(
            f"[{data.image_height}, {data.image_width}] differs from model.image_size "
            f"{list(model.image_size)}; set both to the same size",
            file=file,
            key="data.image_height/image_width",
        )


def check_sites(strategy: StrategyConfig, model: DetectorConfig, *, file: str) -> None:
    """The shared site keys (`tokens.layers`, `queries.layers`) name layers the detector has,
    so a recipe (or a grid row) with a site beyond them fails at validation, not when built."""
    if not isinstance(strategy, SparseConfig):
        return
    for key, plan, depth, what in (
        ("tokens", strategy.tokens, model.vit.depth, "backbone blocks"),
        ("queries", strategy.queries, model.decoder.layers, "decoder layers"),
    ):
        if any(not 0 <= layer < depth for layer in plan.layers):
            raise UserError(
                f"{plan.layers} has a layer beyond the detector's {depth} {what}; use 0 .. "
                f"{depth - 1}",
                file=file,
                key=f"strategy.{key}.layers",
            )


def check_label(name: str, *, file: str, key: str) -> None:
    """A name that labels folders, table rows and progress bars: one line of printable text
    (a line break or other control character would split the row, or hide in a folder name)."""
    bad = next((c for c in name if unicodedata.category(c) in ("Cc", "Zl", "Zp")), None)
    if bad is not None:
        raise UserError(
            f"{name!r} holds {bad!r}, a control character or line break; give a name of "
            "printable characters on one line",
            file=file,
            key=key,
        )


def check_seed(seed: int, *, file: str, key: str) -> None:
    """A seed every random generator of a run accepts: 0 to `SEED_MAX`."""
    if not 0 <= seed <= SEED_MAX:
        raise UserError(f"{seed} is outside [0, {SEED_MAX}]; use e.g. 0", file=file, key=key)


def strategy_config(table: Any, *, file: str) -> StrategyConfig:
    """The `[strategy]` table validated by the config class of the strategy it names."""
    if not isinstance(table, dict):
        raise UserError(
            f"got {table!r}; expected a table with name and tkr", file=file, key="strategy"
        )
    name = table.get("name", "dense")
    if not isinstance(name, str):
        raise UserError(
            f"got {name!r}; expected a strategy name string", file=file, key="strategy.name"
        )
    try:
        cls = registry.get(name)
    except UserError as err:
        raise UserError(err.message, file=file, key=err.key) from None
    return build(cls.config_class, table, file=file, prefix="strategy")


def load_recipe(path: str | Path, overrides: list[str] | tuple[str, ...] = ()) -> Recipe:
    """Read, merge, override and validate a recipe before any work starts."""
    file = str(path)
    data = apply_overrides(resolve_chain(Path(path)), list(overrides))
    try:
        recipe = recipe_from_table(data, file=file)
    except UserError as err:
        named = where_written(err, file, overrides)
        if named is None:
            raise
        raise named from None
    recipe.overrides = tuple(overrides)
    return recipe


def where_written(
    err: UserError, file: str, overrides: list[str] | tuple[str, ...]
) -> UserError | None:
    """`err`, about the recipe `file` read with `overrides`, naming where its bad value is
    written when that is not `file` itself: the last `--set` that wrote its key, or the base
    file that holds it; None where `file` holds it (or no file does: a default)."""
    setter = setter_of(err.key, overrides)
    if setter is not None:
        # The bad value came from the command line, not the file: say which argument.
        return UserError(err.message, file=f"{file} (--set {setter})", key=err.key)
    source = file_setting(Path(file), err.key) if err.key and err.file == file else None
    if source is None or source == Path(file):
        return None
    # The bad value is written in a base, which the recipe given does not show.
    return UserError(err.message, file=f"{source.resolve()} (base of {file})", key=err.key)


def setter_of(key: str | None, overrides: list[str] | tuple[str, ...]) -> str | None:
    """The last `--set` that wrote `key` (or the table or array holding it, or a key inside it:
    `model.vit.dim.x=1` makes `model.vit.dim` a table), if any did."""
    if not key:
        return None
    for text in reversed(overrides):
        target = ".".join(parse_override(text)[0])
        if key == target or key.startswith((f"{target}.", f"{target}[")):
            return text
        if target.startswith(f"{key}."):
            return text
    return None


_ARRAY = re.compile(r"\[\n((?:    [^\[\]\n]*,\n)+)\]")


def _inline_arrays(text: str) -> str:
    """Put arrays of scalars on one line, as people write them."""
    return _ARRAY.sub(
        lambda m: (
            "[" + ", ".join(line.strip().rstrip(",") for line in m.group(1).splitlines()) + "]"
        ),
        text,
    )


__all__ = [
    "Recipe",
    "SECTIONS",
    "check_seed",
    "load_recipe",
    "recipe_from_table",
]
