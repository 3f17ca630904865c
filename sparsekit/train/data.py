"""Training batches that can start anywhere in an epoch without drawing any randomness twice."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any, cast

import torch
from torch.utils.data import DataLoader, Dataset

from sparsekit.data.loader import ShuffleBatchSampler, StreamBatchSampler, train_loader
from sparsekit.errors import UserError
from sparsekit.recipe import Recipe


def train_batches(
    recipe: Recipe, rank: int, world_size: int
) -> Callable[[int, int], Iterator[dict[str, Any]]]:
    """`(epoch, skip) -> batches` of this process's share of the training split.

    The batch order of an epoch depends only on the seed and the epoch, and skipped batches are
    never loaded, so a resumed run's augmentation draws the same numbers the uninterrupted run
    drew: from the main process's generator, which the checkpoint keeps, with `train.workers =
    0`; with worker processes, from one seeded per sample (`SeededSamples`).
    """
    cfg = recipe.train
    loader = train_loader(
        recipe.data, cfg.batch_size, cfg.workers, seed=recipe.seed, rank=rank, world_size=world_size
    )
    sampler = cast(StreamBatchSampler | ShuffleBatchSampler, loader.batch_sampler)
    sampler.set_epoch(0)
    if next(iter(sampler), None) is None:  # before a step, a progress bar or a file
        raise no_full_batch(recipe, world_size)

    def batches(epoch: int, skip: int) -> Iterator[dict[str, Any]]:
        sampler.set_epoch(epoch)
        plan = list(sampler)[skip:]
        # A generator of its own: otherwise creating the iterator draws its base seed from the
        # global generator, and a resumed run (which creates one more) would drift.
        seed = torch.Generator().manual_seed(recipe.seed * 7919 + epoch * 104729 + rank)
        rest = DataLoader(
            loader.dataset
            if not cfg.workers
            else SeededSamples(loader.dataset, recipe.seed, epoch),
            batch_sampler=plan,
            collate_fn=loader.collate_fn,
            num_workers=cfg.workers,
            generator=seed,
            # Page-locked batches copy to a GPU without a staging copy, and asynchronously
            # (`device.to_device` moves them with non_blocking).
            pin_memory=cfg.device.startswith("cuda"),
        )
        yield from rest

    return batches


class SeededSamples(Dataset):
    """`dataset` with the random draws of each sample (its augmentation) made from torch's
    generator seeded by the run's seed, the epoch and the sample. Worker processes seed
    themselves once, when they start, and deal the batches out in turn: what a sample drew
    depended on which worker loaded it and how many it had loaded before, so a resumed run,
    whose workers start mid-epoch, augmented every later sample differently. Used only in
    worker processes: the main process's generator is the run's own (dropout, routing)."""

    def __init__(self, dataset: Any, seed: int, epoch: int) -> None:
        self.dataset, self.seed, self.epoch = dataset, seed, epoch

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, i: int) -> Any:
        torch.manual_seed(((self.seed * 1_000_003 + self.epoch) * 1_000_003 + i) % 2**63)
        return self.dataset[i]


def no_full_batch(recipe: Recipe, world_size: int) -> UserError:
    """The error of a training split too small for one batch per process."""
    # The key that sizes the split: a count of synthetic scenes, or a dataset's scene names.
    key = "data.train_scenes" if recipe.data.source == "synthetic" else "data.train_split"
    return UserError(
        f"an epoch of the train split holds no full batch; give {key} at least "
        f"train.batch_size x processes ({recipe.train.batch_size} x {world_size}) scenes",
        file=recipe.source,
        key=key,
    )
