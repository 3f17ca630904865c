"""`--resume` continues the run a folder holds: the recipe it resumes with may differ from the
one the run was started with (the folder's `recipe.toml`) only in keys that leave every step's
arithmetic as it was."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from sparsekit.errors import UserError
from sparsekit.recipe import Recipe
from sparsekit.recipe.load import flatten, toml_value
from sparsekit.train.config import CHECKPOINT_KEYS

# The keys a resume may change, in the dotted form of the resolved recipe. Each one is safe
# because a resumed run takes its weights, optimiser and schedule state, data position and
# random generators from last.pt, and none of these keys enters a step's computation:
RESUMABLE_KEYS = frozenset(
    {
        # A label of progress bars, tables and eval.json; it defaults to the recipe file's
        # stem, so a copy of the recipe under another name resumes too.
        "name",
        # Where training stops, not how a step runs (the cosine spans train.steps, not this).
        "train.max_minutes",
        # When metrics.jsonl gets a line: logging only.
        "train.log_every",
        # When last.pt is written: saving reads the state (and the generators) without drawing.
        "train.checkpoint_every",
        # The same operations on more or fewer cores (reductions may round differently in the
        # last bits, as on another machine).
        "train.threads",
        # The same run on a GPU or the CPU: the weights, the optimiser state and the
        # generators' numbers (drawn on the CPU) carry over; kernels round differently.
        "train.device",
        # Read only for the run's first weights: a resume takes every weight from last.pt. The
        # path moves with the run folder (a grid's OUT/pretrain/final.pt) or the checkout, as
        # grid resume allows. A checkpoint of other weight names would split the parameter
        # groups of init_lr_scale otherwise; last.pt's optimiser state then does not fit them.
        # The same holds for train.backbone_init.
        *(f"train.{key}" for key in CHECKPOINT_KEYS),
        # Where the synthetic scenes are cached; what is generated depends on the data keys.
        "data.cache_dir",
    }
)

# Keys people change to train on, and why that is another run (named in the refusal).
WHY_ANOTHER_RUN = {
    "train.steps": "the learning-rate cosine decays over train.steps, so every remaining step "
    "would take another rate",
    "train.workers": "DataLoader worker processes seed the augmentation themselves",
}

ABSENT = object()


def check_same_run(out: Path, recipe: Recipe) -> None:
    """Refuse to resume the run in `out` with `recipe` where it differs from `out/recipe.toml`
    (the resolved recipe the run was started with) in a key outside `RESUMABLE_KEYS`.

    A folder without `recipe.toml` passes here; the recipe its last.pt keeps is compared when
    that loads (`check_same_checkpoint_run`).
    """
    path = out / "recipe.toml"
    if not path.is_file():
        return
    stored = read_stored_recipe(path, "restore it to resume the run, or give a new --out")
    refuse_other_run(stored, recipe, path)


def read_stored_recipe(path: Path, remedy: str) -> dict[str, Any]:
    """The resolved recipe a run folder keeps (`recipe.toml`); one that cannot be read is a
    user error naming it, with `remedy`."""
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError, RecursionError) as err:
        raise UserError(
            f"cannot read the recipe this run was started with ({type(err).__name__}); {remedy}",
            file=str(path),
        ) from None


def check_same_checkpoint_run(path: Path, stored: Any, recipe: Recipe) -> None:
    """Refuse to resume from the checkpoint `path` with `recipe` where it differs from the
    recipe `stored` that the checkpoint keeps (`Trainer.state`): a run folder whose
    recipe.toml was lost, or whose last.pt is another run's, is refused as `check_same_run`
    refuses a changed recipe. A checkpoint without a readable recipe passes."""
    try:
        table = tomllib.loads(stored) if isinstance(stored, str) else None
    except tomllib.TOMLDecodeError:
        table = None
    if table is not None:
        refuse_other_run(table, recipe, path)


def refuse_other_run(stored: dict[str, Any], recipe: Recipe, path: Path) -> None:
    """The refusal of both checks: the first key outside `RESUMABLE_KEYS` where `recipe`
    differs from the `stored` one read from `path`, with both values."""
    new = tomllib.loads(recipe.to_toml())
    key = first_difference(stored, new)
    if key is None:
        return
    was, now = flatten(stored).get(key, ABSENT), flatten(new).get(key, ABSENT)
    why = f" ({WHY_ANOTHER_RUN[key]})" if key in WHY_ANOTHER_RUN else ""
    raise UserError(
        f"the run was started with {shown(was)}, this recipe has {shown(now)}{why}; --resume "
        "continues the same run, so a changed recipe needs a new --out (a resume may change "
        f"only {', '.join(sorted(RESUMABLE_KEYS))})",
        file=str(path),
        key=key,
    )


def first_difference(
    stored: dict[str, Any], new: dict[str, Any], allowed: frozenset[str] = RESUMABLE_KEYS
) -> str | None:
    """The first dotted key (in the stored recipe's order, then the new one's) outside
    `allowed` whose value differs or is set in only one of the two recipes."""
    was, now = flatten(stored), flatten(new)
    for key in [*was, *(k for k in now if k not in was)]:
        if key not in allowed and was.get(key, ABSENT) != now.get(key, ABSENT):
            return key
    return None


def shown(value: Any) -> str:
    """A value as the recipe writes it; a key one recipe lacks as `(not set)`."""
    return "(not set)" if value is ABSENT else toml_value(value)
