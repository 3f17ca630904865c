"""The `[train]` table of a recipe."""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

# Threads and DataLoader workers beyond this overflow torch or fork without end.
PROCESS_MAX = 1024
# The keys naming a checkpoint file, relative to the recipe file that sets them.
CHECKPOINT_KEYS = ("init", "backbone_init")
# The files `sparsekit train` writes into a run folder, and `sparsekit eval` into its --out.
RUN_FILES = ("recipe.toml", "metrics.jsonl", "last.pt", "final.pt")
EVAL_FILES = ("eval.json", "predictions.json", "gt.json")
# What `train.device` may name; whether this machine has it is checked when a run starts.
DEVICE_NAME = re.compile(r"cpu|cuda(:\d+)?")


@dataclass
class TrainConfig:
    """How a detector is trained.

    Attributes:
        steps: optimiser steps.
        batch_size: samples (of all views) per step and process.
        lr: peak AdamW learning rate.
        weight_decay: AdamW weight decay.
        lr_warmup_steps: linear learning-rate warm-up before the cosine decay.
        min_lr_ratio: the cosine decays to `lr * min_lr_ratio`.
        grad_clip: max gradient norm (0 disables clipping).
        bf16: autocast the forward pass to bfloat16.
        init: checkpoint to start from (a path relative to the recipe, or empty for scratch).
        backbone_init: an EVA-02 checkpoint in timm's layout (`.safetensors`, or `.pth` read
            with `weights_only=True`) that the ViT starts from, the rest of the detector fresh
            (`sparsekit.model.checkpoint.load_eva02`: keys mapped, the patch kernel and the
            position table resized, missing and unexpected keys logged); a path relative to
            the recipe. Left unread when `init` is set: that checkpoint holds a backbone.
        init_lr_scale: learning-rate multiplier of the parameters `init` (or `backbone_init`)
            provides; those it lacks (a strategy's new scorers, or the decoder) train at the
            full `lr`. DynamicViT fine-tunes its pretrained backbone at 0.01 of the
            predictors' rate (`bone_lr_scale`); StreamPETR's configs train the backbone at 0.1.
        log_every: steps between `metrics.jsonl` lines.
        checkpoint_every: steps between checkpoints.
        max_minutes: stop early after this much wall-clock training (0: no limit).
        threads: torch intra-op threads of training and of `sparsekit eval` (0: torch's
            default).
        workers: DataLoader worker processes.
        device: where training and `sparsekit eval` compute: `cpu`, `cuda` (under `torchrun`,
            each process the GPU of its `LOCAL_RANK`) or `cuda:N`. Checked when a run
            starts (`sparsekit check` passes a GPU recipe on a machine without one).
    """

    steps: int = 1000
    batch_size: int = 1
    lr: float = 4e-4
    weight_decay: float = 0.01
    lr_warmup_steps: int = 50
    min_lr_ratio: float = 0.01
    grad_clip: float = 35.0
    bf16: bool = False
    init: str = ""
    backbone_init: str = ""
    init_lr_scale: float = 1.0
    log_every: int = 10
    checkpoint_every: int = 200
    max_minutes: float = 0.0
    threads: int = 0
    workers: int = 0
    device: str = "cpu"

    def validate(self) -> None:
        if not DEVICE_NAME.fullmatch(self.device):
            raise ValueError(f"device: {self.device!r} is no device; use cpu, cuda or cuda:N")
        for key in ("steps", "batch_size", "log_every", "checkpoint_every"):
            if getattr(self, key) < 1:
                raise ValueError(f"{key}: {getattr(self, key)} is below 1; use a positive integer")
        if self.lr <= 0:
            raise ValueError(f"lr: {self.lr} is not positive; use e.g. 4e-4")
        if not 0 < self.init_lr_scale <= 1:
            raise ValueError(
                f"init_lr_scale: {self.init_lr_scale} is outside (0, 1]; use e.g. 0.01 to keep "
                "the pretrained weights nearly fixed, 1 to train all at lr"
            )
        if not 0 <= self.min_lr_ratio <= 1:
            raise ValueError(f"min_lr_ratio: {self.min_lr_ratio} is outside [0, 1]")
        for key in (
            "weight_decay",
            "grad_clip",
            "max_minutes",
            "lr_warmup_steps",
            "threads",
            "workers",
        ):
            if getattr(self, key) < 0:
                raise ValueError(f"{key}: {getattr(self, key)} is negative; use 0 or more")
        if self.weight_decay > 1 and self.lr * self.weight_decay > 1:
            # AdamW scales every decayed weight by 1 - lr * weight_decay a step: past 1 that
            # overshoots zero (past 2 it grows the weights without bound), which the run only
            # showed as weights gone infinite, blamed on train.lr. With a decay of at most 1,
            # only an lr above 1 gets there: the lr's mistake, which training names.
            raise ValueError(
                f"weight_decay: {self.weight_decay:g} at lr {self.lr:g} scales the weights by "
                f"1 - lr * weight_decay = {1 - self.lr * self.weight_decay:g} a step, which does "
                "not decay them; keep lr * weight_decay at most 1, e.g. weight_decay = 0.01"
            )
        for key in CHECKPOINT_KEYS:
            path = getattr(self, key)
            if not path.startswith("~"):
                continue
            try:
                Path(path).expanduser()
            except RuntimeError:
                raise ValueError(
                    f"{key}: {path!r} names a home folder this machine does not know; give "
                    "the checkpoint's path relative to the recipe, or an absolute one"
                ) from None
        for key in ("threads", "workers"):
            if getattr(self, key) > PROCESS_MAX:
                raise ValueError(
                    f"{key}: {getattr(self, key)} is too many; use 0 (the default) to {PROCESS_MAX}"
                )
