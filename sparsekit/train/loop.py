"""`sparsekit train`: AdamW with a warmed-up cosine, checkpoints, exact resume, one or many
processes."""

from __future__ import annotations

import json
import math
import sys
import time
import warnings
from collections.abc import Callable, Collection, Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from sparsekit.atomic import WRITE_REFUSED, atomic_write_text, remove_stale_temps
from sparsekit.device import process_device, to_device
from sparsekit.errors import UserError, not_utf8
from sparsekit.model.detector import Detector
from sparsekit.progress import progress_bar
from sparsekit.recipe import Recipe
from sparsekit.train.build import build_detector, load_backbone, load_weights, read_checkpoint
from sparsekit.train.checkpoint import restore_rng_state, rng_state, save_checkpoint
from sparsekit.train.distributed import (
    World,
    any_rank,
    close_world,
    gather_on_main,
    init_world,
    mean_over_ranks,
)
from sparsekit.train.lock import hold_folder
from sparsekit.train.same_run import check_same_checkpoint_run, check_same_run

LAST = "last.pt"


class TrainingDiverged(UserError):
    """The loss stopped being a number; the last good checkpoint is kept."""


def lr_factor(step: int, warmup: int, total: int, floor: float) -> float:
    """Linear warm-up to 1 over `warmup` steps, then cosine decay to `floor` at `total`."""
    if step < warmup:
        return (step + 1) / warmup
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    return floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * progress))


def parameter_groups(
    model: nn.Module,
    weight_decay: float,
    lr: float,
    pretrained: Collection[str] = (),
    pretrained_lr_scale: float = 1.0,
) -> list[dict[str, Any]]:
    """AdamW groups: no weight decay on norms, biases, embeddings and anchors (1-D or tables);
    the parameters named in `pretrained` at `lr * pretrained_lr_scale`, the others at `lr`.
    Empty groups are left out; at scale 1 there are only the two weight-decay groups (the
    layout of checkpoints written before the scale existed, which `--resume` then reads)."""
    split = pretrained_lr_scale != 1.0
    groups: dict[tuple[bool, bool], list[nn.Parameter]] = {}
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        flat = p.dim() < 2 or "anchor" in name or "pos_embed" in name
        groups.setdefault((flat, split and name in pretrained), []).append(p)
    return [
        {
            "params": params,
            "weight_decay": 0.0 if flat else weight_decay,
            "lr": lr * (pretrained_lr_scale if loaded else 1.0),
        }
        for (flat, loaded), params in sorted(groups.items())
    ]


@dataclass
class Position:
    """Where training is: optimiser steps done, and the data epoch and batch within it."""

    step: int = 0
    epoch: int = 0
    batch: int = 0


# What every refusal of a checkpoint's training state tells the user to do instead.
RESUME_ONLY = (
    "resume only a run folder written by `sparsekit train` with this recipe, or give a new --out"
)


def check_position(position: Position, steps: int, path: Path) -> None:
    """A checkpoint's position is one a run of `steps` steps reaches: counts >= 0, and at most
    `steps` steps done (train.steps is the same as the run's: `check_same_run`)."""
    for key, value in vars(position).items():
        most = steps if key == "step" else math.inf
        if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= most:
            bound = f"a step from 0 to train.steps {steps}" if key == "step" else "a count >= 0"
            raise UserError(
                f"{value!r} is not {bound}; {RESUME_ONLY}",
                file=str(path),
                key=f"position.{key}",
            )


def missing_teacher(recipe: Recipe, wants_teacher: bool) -> UserError | None:
    """The refusal of a recipe whose strategy distils from a dense teacher (`wants_teacher`)
    without the teacher's weights (`train.init` empty); None where training has them."""
    if not wants_teacher or recipe.train.init:
        return None
    return UserError(
        f"strategy {recipe.strategy.name!r} distils from a dense teacher, whose weights "
        "train.init gives, but it is empty; set train.init to the dense checkpoint (e.g. "
        "checkpoints/tiny-dense.pt), or set strategy.distill_weight = 0",
        file=recipe.source or None,
        key="train.init",
    )


class Trainer:
    """One training run of a recipe into a run folder.

    Args:
        recipe: the validated recipe.
        out: the run folder (`recipe.toml`, `metrics.jsonl`, `last.pt`, `final.pt`).
        make_batches: makes the `(epoch, skip) -> iterator of batches` of this process,
            deterministic in the epoch, starting after `skip` batches of it; called once the
            model and its checkpoint have loaded, so that a checkpoint of another detector is
            refused before minutes of data generation.
        world: this process among the training processes.
    """

    def __init__(
        self,
        recipe: Recipe,
        out: Path,
        make_batches: Callable[[], Callable[[int, int], Iterator[dict[str, Any]]]],
        world: World,
    ) -> None:
        self.recipe, self.out, self.world = recipe, out, world
        cfg = recipe.train
        self.device = process_device(cfg.device, key="train.device", file=recipe.source or None)
        self.model: Detector = build_detector(recipe)
        loaded: set[str] = set()
        if cfg.init:
            loaded = load_weights(self.model, recipe.resolve_path(cfg.init))
        elif cfg.backbone_init:
            loaded = load_backbone(self.model, recipe.resolve_path(cfg.backbone_init))
        self.model.to(self.device)
        self.teacher = self.build_teacher() if self.model.strategy.wants_teacher else None
        self.net: nn.Module = self.model
        if world.size > 1:
            # Strategies skip scorers at some sites, so not every parameter gets a gradient.
            self.net = nn.parallel.DistributedDataParallel(
                self.model,
                device_ids=[self.device] if self.device.type == "cuda" else None,
                find_unused_parameters=True,
            )
        self.optimizer = torch.optim.AdamW(
            parameter_groups(self.model, cfg.weight_decay, cfg.lr, loaded, cfg.init_lr_scale),
            lr=cfg.lr,
            betas=(0.9, 0.999),
            fused=True,
        )
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(
            self.optimizer,
            lambda s: lr_factor(s, cfg.lr_warmup_steps, cfg.steps, cfg.min_lr_ratio),
        )
        self.position = Position()
        self.update_lr = self.scheduler.get_last_lr()[0]  # the lr of the latest update
        self.generator = torch.Generator().manual_seed(recipe.seed * 1000 + world.rank)
        self.batches = make_batches()

    def build_teacher(self) -> Detector:
        """The frozen dense detector a distilling strategy learns from: the recipe's `[model]`
        without a strategy, with the weights of `train.init`, in inference mode (the stem's
        BatchNorm on its running statistics, as DynamicViT's teacher)."""
        init = self.recipe.train.init
        if (missing := missing_teacher(self.recipe, wants_teacher=True)) is not None:
            raise missing
        teacher = Detector(self.recipe.model)
        load_weights(teacher, self.recipe.resolve_path(init))
        teacher.eval().requires_grad_(False).to(self.device)
        return teacher

    def state(self) -> dict[str, Any]:
        """Everything a resume needs to continue exactly where this run is (every process
        calls it: under torchrun, `ranks` holds each process's own random generators and
        memory, which differ from the main process's)."""
        own = {
            "rng": rng_state(self.device),
            "generator": self.generator.get_state(),
            "memory": self.model.memory.state_dict(),
        }
        ranks = gather_on_main(own, self.world) if self.world.size > 1 else None
        return {
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "position": vars(self.position).copy(),
            **own,
            **({"ranks": ranks} if ranks is not None else {}),
            "recipe": self.recipe.to_toml(),
        }

    def resume(self, path: Path) -> None:
        """Continue from a checkpoint written by `state`."""
        data = read_checkpoint(path)
        if "optimizer" not in data:
            raise UserError(
                "not a training checkpoint (no optimizer state); use --resume only "
                "on a run folder written by `sparsekit train`",
                file=str(path),
            )
        try:
            self.model.load_state_dict(data["model"])
        except UserError as err:  # another architecture; the detector does not know the file
            raise UserError(err.message, file=str(path)) from None
        check_same_checkpoint_run(path, data.get("recipe"), self.recipe)
        base_lrs = list(self.scheduler.base_lrs)  # the recipe's rates, as the run had them
        try:
            self.optimizer.load_state_dict(data["optimizer"])
            if any(
                isinstance(v, torch.Tensor) and v.is_floating_point() and v.isnan().any()
                for state in self.optimizer.state.values()
                for v in state.values()
            ):  # every update from it would be NaN, which training would blame on train.lr
                raise ValueError("the optimizer state holds NaN")
            self.scheduler.load_state_dict(data["scheduler"])
            self.position = Position(**data["position"])
            # This process's own generators and memory, where the run had as many processes
            # (else the main process's: the data is sharded anew anyway).
            ranks = data.get("ranks")
            own = data
            if isinstance(ranks, list) and len(ranks) == self.world.size > 1:
                own = ranks[self.world.rank]
            restore_rng_state(own["rng"], self.device)
            self.generator.set_state(own["generator"])
            self.model.memory.load_state_dict(own["memory"])
        except (KeyError, TypeError, ValueError, RuntimeError, IndexError) as err:
            raise UserError(
                f"holds a training state this run cannot continue ({type(err).__name__}: "
                f"{str(err).splitlines()[0] if str(err) else 'no detail'}); {RESUME_ONLY}",
                file=str(path),
            ) from None
        check_position(self.position, self.recipe.train.steps, path)
        schedule = self.scheduler
        if schedule.base_lrs != base_lrs or schedule.last_epoch != self.position.step:
            # The schedule steps once a step from this recipe's rates: anything else is no state
            # of this run, and its next rate a wrong one (or a traceback).
            raise UserError(
                f"holds a schedule at step {schedule.last_epoch!r} from rates "
                f"{schedule.base_lrs!r}, where this run is at step {self.position.step} from "
                f"{base_lrs}; {RESUME_ONLY}",
                file=str(path),
                key="scheduler",
            )

    def save(self, name: str = LAST) -> None:
        """Write the checkpoint `name`; raises `TrainingDiverged` instead where the weights are
        not finite (every rank checks, so all of them stop alike)."""
        if not self.weights_finite():
            raise self.weights_diverged()
        self.write_checkpoint(name, self.state())

    def write_checkpoint(self, name: str, payload: dict[str, Any]) -> None:
        """Write `payload` as the checkpoint `name` (on the main process); a disk that refuses
        it (full, read-only) is one line saying which checkpoint is kept."""
        if not self.world.main:
            return
        with self.writing(self.out / name):
            save_checkpoint(self.out / name, payload)

    @contextmanager
    def writing(self, path: Path) -> Iterator[None]:
        """Around a write of the run's file `path`: an OSError of a disk that would not take it
        (`WRITE_REFUSED`: full, read-only) becomes one line, after the step it was written at,
        saying what is kept and how to go on once there is room; any other is raised as it is."""
        try:
            yield
        except OSError as err:
            if err.errno not in WRITE_REFUSED:
                raise
            again = "continue with --resume" if (self.out / LAST).is_file() else "run it again"
            reason = err.strerror or type(err).__name__
            raise UserError(
                f"cannot be written ({reason}) after step {self.position.step}; {self.kept()}; "
                f"free some space (or make the folder writable) and {again}",
                file=str(path),
            ) from None

    def weights_finite(self) -> bool:
        """Whether every trainable weight is a finite number (one pass over them: checked where
        a checkpoint is written or a step fails, not every step)."""
        params = [p for p in self.model.parameters() if p.requires_grad]
        largest = torch.nn.utils.get_total_norm(params, norm_type=math.inf)  # NaN propagates
        return not params or bool(torch.isfinite(largest))

    def weights_diverged(self) -> TrainingDiverged:
        """The error for weights that an update made infinite or NaN (a huge lr): their loss can
        still be finite, so only the weights tell."""
        return TrainingDiverged(
            f"the weights are not finite after step {self.position.step} (updated at lr "
            f"{self.update_lr:g}); {self.kept()}; lower train.lr",
            file=str(self.out),
            key="weights",
        )

    def loss_diverged(self, losses: dict[str, float]) -> TrainingDiverged:
        """The error for a loss (the mean over the processes) that is not finite, naming the
        first term that is not. At step 0 no update has been made yet, so no learning rate is
        to blame: a loss weight so large that the weighted term overflows float32
        (`model.loss.cls_weight = 1e300`) is."""
        bad = next((k for k, v in losses.items() if k != "loss" and not math.isfinite(v)), None)
        term = f" (its term {bad} is {losses[bad]})" if bad is not None else ""
        why, remedy = "", "lower train.lr or enable train.grad_clip"
        if self.position.step == 0:
            why = ", before any update (so not from train.lr)"
            what = "that loss" if bad is not None else "the losses"
            remedy = (
                f"lower the weight of {what} ([model.loss] or the strategy's), or look for "
                "values in the data that are not finite"
            )
        return TrainingDiverged(
            f"loss is {losses['loss']} at step {self.position.step}{term}{why}; "
            f"{self.kept()}; {remedy}",
            file=str(self.out),
            key="loss",
        )

    def log(self, record: dict[str, Any]) -> None:
        if not self.world.main:
            return
        path = self.out / "metrics.jsonl"
        # A line torn by a full disk is trimmed by the resume.
        with self.writing(path), open(path, "a", encoding="utf-8") as f:
            f.write(json.dumps(record) + "\n")

    def kept(self) -> str:
        """Where a diverged run's last good weights are (checkpoints are saved only after a
        step whose loss and weights were finite)."""
        if (self.out / LAST).is_file():
            return f"the last good checkpoint is {self.out / LAST}"
        return "no checkpoint was written before"

    def step(self, batch: dict[str, Any]) -> dict[str, float]:
        """One optimiser step; raises `TrainingDiverged` where the loss, or the weights that the
        step before left, are not finite."""
        cfg = self.recipe.train
        self.net.train()
        batch = to_device(batch, self.device)
        try:
            with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=cfg.bf16):
                out = self.net(batch, step=self.position.step, generator=self.generator)
            teacher = None
            if self.teacher is not None:
                with torch.no_grad():
                    teacher = self.teacher.image_outputs(batch)
            losses = self.model.losses(out, batch, teacher)
        except (RuntimeError, ValueError):
            # Weights that the last update made infinite fail here (the Hungarian matching
            # refuses NaN costs) before any loss can say so.
            if not self.weights_finite():
                raise self.weights_diverged() from None
            raise
        record = {k: float(v.detach()) for k, v in losses.items()}
        record["keep_tokens"] = out.state.mean_fraction("backbone")
        record["keep_queries"] = out.state.mean_fraction("decoder")
        # The mean over the processes: what is logged, and a NaN on one process stops them all.
        record = mean_over_ranks(record, self.world)
        if not math.isfinite(record["loss"]):
            raise self.loss_diverged(record)
        self.optimizer.zero_grad(set_to_none=True)
        losses["loss"].backward()
        # The norm before clipping, logged either way (max_norm inf only measures it).
        limit = cfg.grad_clip if cfg.grad_clip > 0 else math.inf
        grad_norm = torch.nn.utils.clip_grad_norm_(self.model.parameters(), limit)
        self.update_lr = self.scheduler.get_last_lr()[0]
        self.optimizer.step()
        self.scheduler.step()
        record["grad_norm"] = float(grad_norm)  # of the gradients DDP averaged: every process's
        return record

    def stream(self) -> Iterator[dict[str, Any]]:
        """Batches from the current position on, epoch after epoch."""
        from sparsekit.train.data import no_full_batch

        while True:
            empty = True
            for batch in self.batches(self.position.epoch, self.position.batch):
                empty = False
                yield batch
            if empty and self.position.batch == 0:
                raise no_full_batch(self.recipe, self.world.size)
            self.position.epoch += 1
            self.position.batch = 0

    def run(self) -> Path:
        """Train to `train.steps` (or `train.max_minutes`), checkpointing on the way."""
        cfg = self.recipe.train
        start = time.monotonic()
        bar = progress_bar(
            total=cfg.steps,
            initial=self.position.step,
            enabled=self.world.main,
            desc=self.recipe.name,
            unit="step",
        )
        recent: list[float] = []
        for batch in self.stream():
            if self.position.step >= cfg.steps:
                break
            tick = time.monotonic()
            record = self.step(batch)
            self.position.step += 1
            self.position.batch += 1
            recent = [*recent[-19:], time.monotonic() - tick]
            # The postfix shows with the update's redraw: refreshing it too would draw every step.
            bar.set_postfix(
                loss=f"{record['loss']:.3f}", it_s=f"{len(recent) / sum(recent):.2f}", refresh=False
            )
            bar.update(1)
            if self.position.step % cfg.log_every == 0 or self.position.step == cfg.steps:
                self.log(
                    {
                        "step": self.position.step,
                        "lr": self.scheduler.get_last_lr()[0],
                        "seconds": round(time.monotonic() - start, 2),
                        **record,
                    }
                )
            # Each process reads its own clock: one out of time stops them all at this step.
            out_of_time = time.monotonic() - start > 60 * cfg.max_minutes
            if cfg.max_minutes and any_rank(out_of_time, self.world, self.device):
                break
            if self.position.step % cfg.checkpoint_every == 0:
                self.save()
        bar.close()
        self.save()
        self.write_checkpoint(
            "final.pt", {"model": self.model.state_dict(), "recipe": self.recipe.to_toml()}
        )
        return self.out / "final.pt"

    def trim_log(self) -> None:
        """Drop log lines past the resumed step (written after the last checkpoint)."""
        path = self.out / "metrics.jsonl"
        if not (self.world.main and path.exists()):
            return
        try:
            lines = path.read_text(encoding="utf-8").splitlines()
        except UnicodeDecodeError as err:  # nothing this module writes: JSON is ASCII here
            raise UserError(
                f"cannot read the training log ({not_utf8(err)}); metrics.jsonl holds the JSON "
                "lines `sparsekit train` writes: remove that line (or the file) and resume",
                file=str(path),
            ) from None
        kept = [ln for ln in lines if _logged_step(ln) <= self.position.step]
        atomic_write_text(path, "".join(ln + "\n" for ln in kept))


def _logged_step(line: str) -> float:
    """The step of a metrics.jsonl line; infinite (so trimmed) for a blank line or one torn by
    a kill mid-write, which the resumed run writes again."""
    try:
        record = json.loads(line)
    except (ValueError, RecursionError):  # also an integer too long, nesting too deep
        return math.inf
    step = record.get("step") if isinstance(record, dict) else None
    return step if isinstance(step, int) else math.inf


def warmup_outlasts_training(recipe: Recipe) -> str | None:
    """A warning where the strategy's linear warm-up of its keep ratios is longer than the
    training: the run never reaches its target ratios and is scored (and timed) at ratios it
    did not train at (e.g. a grid's `--set train.steps=100` under rows warming up over 150)."""
    strategy = recipe.strategy
    steps = getattr(strategy, "warmup_steps", 0)
    if strategy.name == "dense" or getattr(strategy, "warmup", None) != "linear":
        return None
    if steps <= recipe.train.steps:
        return None
    return UserError(
        f"{steps} steps of linear warm-up outlast train.steps {recipe.train.steps}: the run "
        f"ends at {recipe.train.steps / steps:.0%} of the way to its target keep ratios; "
        "shorten strategy.warmup_steps or lengthen training",
        file=recipe.source,
        key="strategy.warmup_steps",
    ).line()


def train(recipe: Recipe, out: Path, resume: bool = False) -> Path:
    """Train a recipe into `out` (resuming from `out/last.pt` with `resume`, which refuses a
    recipe that is not the run's: `same_run.check_same_run`); returns the final checkpoint's
    path."""
    from sparsekit.train.data import train_batches

    # NCCL carries CUDA tensors, gloo CPU ones: the backend follows the recipe's device.
    world = init_world(cuda=recipe.train.device.startswith("cuda"))
    with ExitStack() as held:
        held.callback(close_world, world)  # run last: after the folder is let go
        # One process at a time per run folder (`lock.hold_folder`): held before anything in it
        # is read where it exists, else from when it is made.
        if world.main and out.is_dir():
            held.enter_context(hold_folder(out, "a training"))
        if resume and not (out / LAST).is_file():
            raise UserError(f"nothing to resume: no {LAST}; run without --resume", file=str(out))
        if resume:  # before any work: a changed data table would generate scenes first
            check_same_run(out, recipe)
        if recipe.train.threads:
            torch.set_num_threads(recipe.train.threads)
        if world.main and (short := warmup_outlasts_training(recipe)) is not None:
            warnings.warn(short, stacklevel=1)
        # The model, its checkpoint, then the data, before the run folder: a recipe they refuse
        # leaves none behind.
        trainer = Trainer(recipe, out, lambda: train_batches(recipe, world.rank, world.size), world)
        out.mkdir(parents=True, exist_ok=True)
        if world.main:
            held.enter_context(hold_folder(out, "a training"))
            remove_stale_temps(out)  # what an earlier, killed attempt was writing when it died
        if resume:
            trainer.resume(out / LAST)
            trainer.trim_log()
            if world.main:  # a resume and a fresh start look alike otherwise, piped
                print(
                    f"resuming {recipe.name} at step {trainer.position.step} of "
                    f"{recipe.train.steps} from {out / LAST}",
                    file=sys.stderr,
                )
            if world.main and trainer.position.step < recipe.train.steps:
                # A final.pt that a train.max_minutes stop wrote holds weights this run moves on
                # from: a kill before the new one would leave it reading as the run's result
                # (and a grid would take the run for trained).
                (out / "final.pt").unlink(missing_ok=True)
        elif (out / "metrics.jsonl").exists() and world.main:
            (out / "metrics.jsonl").unlink()
        # Only once the checkpoint has loaded: a failed --resume leaves the folder as it was.
        # A resume rewrites it only where check_same_run let a key differ (e.g. the threads).
        if world.main:
            atomic_write_text(out / "recipe.toml", recipe.to_toml())
        return trainer.run()
