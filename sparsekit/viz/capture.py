"""A run folder's checkpoint on the validation split, up to one sample, which is recorded.

The frames before the sample run as in `sparsekit eval` (same order, same seeded generator,
memory reset at the start), so the temporal memory and any random routing of the recorded
sample are those of evaluation.
"""

from __future__ import annotations

from collections.abc import Sized
from dataclasses import dataclass
from pathlib import Path
from typing import Any, cast

import torch

from sparsekit.data.loader import val_loader
from sparsekit.errors import UserError
from sparsekit.model.detector import DetectorOutput
from sparsekit.progress import progress_bar
from sparsekit.recipe import Recipe, load_recipe
from sparsekit.sparsity import DetectorSpec
from sparsekit.train.build import build_detector, load_weights
from sparsekit.viz.record import PassRecord, RecordingStrategy

# Checkpoints of a run folder, in order of preference.
CHECKPOINTS = ("final.pt", "last.pt")


@dataclass
class RecordedSample:
    """One validation sample as the run's detector processed it.

    Attributes:
        recipe: the run's resolved recipe.
        index: the sample's position in the validation split.
        batch: its batch (THE batch format, B = 1).
        output: the detector's output.
        record: what each site processed.
        spec: the detector's shape (token grid, views, sites).
    """

    recipe: Recipe
    index: int
    batch: dict[str, Any]
    output: DetectorOutput
    record: PassRecord
    spec: DetectorSpec


def open_run(run_dir: Path) -> tuple[Recipe, Path]:
    """The resolved recipe of a run folder and its checkpoint (`final.pt`, else `last.pt`)."""
    if not run_dir.is_dir():
        what = "is a file, not a run folder" if run_dir.exists() else "run folder not found"
        raise UserError(f"{what}; give a folder written by `sparsekit train`", file=str(run_dir))
    recipe_path = run_dir / "recipe.toml"
    if not recipe_path.is_file():
        raise UserError(
            "no recipe.toml; give a run folder written by `sparsekit train`", file=str(run_dir)
        )
    recipe = load_recipe(recipe_path)
    for name in CHECKPOINTS:
        if (run_dir / name).is_file():
            return recipe, run_dir / name
    raise UserError(
        f"no checkpoint ({' or '.join(CHECKPOINTS)}); train the run first", file=str(run_dir)
    )


def one_line(err: UserError) -> UserError:
    """`err` cut to one line: the core's checkpoint errors quote torch's message, which runs over
    several lines (and advises `weights_only=False`), where the command line promises one."""
    if "\n" not in err.message:
        return err
    head, _, detail = err.message.splitlines()[0].partition(" (")
    kind = detail.split(":", 1)[0]
    message = f"{head} ({kind}); give a checkpoint written by `sparsekit train`"
    return UserError(message, file=err.file, key=err.key)


def record_sample(
    recipe: Recipe, checkpoint: Path, sample: int, progress: bool = True
) -> RecordedSample:
    """Run the validation frames in order up to `sample` and record that one.

    Args:
        recipe: the run's recipe.
        checkpoint: its weights.
        sample: position in the validation split (0-based, over all scenes in order).
        progress: show a progress bar over the frames run.
    """
    model = build_detector(recipe)
    try:
        load_weights(model, checkpoint, trained=True)
    except UserError as err:
        raise one_line(err) from None
    loader = val_loader(recipe.data)
    size = len(cast(Sized, loader.dataset))
    if not 0 <= sample < size:
        raise UserError(
            f"sample {sample} is outside the validation split of {size} samples; use 0..{size - 1}",
            key="--sample",
        )
    recorder = RecordingStrategy(model.strategy)
    model.strategy = recorder
    model.eval()
    model.reset_memory()
    generator = torch.Generator().manual_seed(recipe.seed)  # as `evaluate` seeds it
    # Counted by hand, so that it ends at the frames run.
    bar = progress_bar(total=sample + 1, desc="viz", unit="frame", enabled=progress)
    with bar, torch.inference_mode():
        for i, batch in enumerate(loader):
            if i < sample:
                model(batch, generator=generator)
                bar.update(1)
                continue
            with recorder.capture() as record:
                output = model(batch, generator=generator)
            bar.update(1)
            return RecordedSample(recipe, sample, batch, output, record, model.spec)
    raise AssertionError("the loader ended before the sample it has")


__all__ = ["CHECKPOINTS", "RecordedSample", "open_run", "record_sample"]
