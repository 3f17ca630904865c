"""Running a grid resumably: one shared dense pre-training, then per run fine-tune, evaluate,
bench, and one appended line in results.jsonl.

A run is finished exactly when its line is in results.jsonl. Anything else in its folder is
work in progress: a rerun with `--resume` continues its training from `last.pt` (or restarts it)
and redoes evaluation and timing, which are cheap next to training.
"""

from __future__ import annotations

import dataclasses
import socket
import subprocess
import sys
import time
import tomllib
import warnings
from collections.abc import Callable
from contextlib import ExitStack
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from sparsekit.atomic import atomic_write_text, remove_stale_temps
from sparsekit.device import check_device
from sparsekit.errors import UserError, check_out_folder, check_out_paths
from sparsekit.grid.expand import Grid, Run, anonymous
from sparsekit.grid.results import (
    METRICS,
    RESULTS,
    append_result,
    cut_torn_tail,
    finished_records,
)
from sparsekit.grid.shard import shard_runs
from sparsekit.grid.spec import PRETRAIN_DIR, BenchSpec
from sparsekit.progress import progress_bar
from sparsekit.recipe import Recipe
from sparsekit.train.config import CHECKPOINT_KEYS, EVAL_FILES, RUN_FILES
from sparsekit.train.lock import hold_folder

RUNS_DIR = "runs"
LAST, FINAL = "last.pt", "final.pt"
# What a grid (or a merge) writes into OUT: its results and the tables made of them.
TABLES = (RESULTS, "results.csv", "results.md", "frontier.png")


@dataclass
class GridOptions:
    """How to run a grid.

    Attributes:
        out: the output folder.
        resume: continue a grid in a non-empty `out`.
        shard: `(I, N)`: run every N-th run starting at I.
        nproc: processes per training (torchrun) instead of the grid's `launch.nproc_per_node`.
        progress: show progress bars.
    """

    out: Path
    resume: bool = False
    shard: tuple[int, int] | None = None
    nproc: int | None = None
    progress: bool = True


def check_out(out: Path, resume: bool) -> None:
    """Refuse to write a fresh grid over an existing one, or into a file (or into a folder
    that holds a folder where the tables go)."""
    check_out_folder(out)
    if not resume and out.exists() and any(out.iterdir()):
        raise UserError(
            "folder exists and is not empty; add --resume to continue the grid in it, or give "
            "a new --out",
            file=str(out),
        )
    check_out_paths(out, "a grid", files=TABLES)


# What a grid writes into OUT first (its grid.toml copy, and that copy's temporary file where
# a kill interrupted it), and later.
GRID_OUTPUT = ("grid.toml", RESULTS, RUNS_DIR, PRETRAIN_DIR)


def holds_grid_output(out: Path) -> bool:
    """Whether the folder `out` holds any of what a grid writes there (`GRID_OUTPUT`)."""
    return any((out / name).exists() for name in GRID_OUTPUT) or any(out.glob(".grid.toml.*.tmp"))


def check_run_paths(out: Path, runs: list[Run], pretrain: bool, nproc: int) -> None:
    """Nothing in OUT stands where the pending `runs` (and the pre-training, if it is to be
    trained) write, before the first of them starts: a folder at a file's place, or a file at
    a folder's, would otherwise end the grid in a traceback when its turn came."""
    trained = RUN_FILES + (("run.toml",) if nproc > 1 else ())
    folders = [RUNS_DIR]
    files = ["grid.toml"]
    if pretrain:
        folders.append(PRETRAIN_DIR)
        files += [f"{PRETRAIN_DIR}/{name}" for name in trained]
    for run in runs:
        folder = f"{RUNS_DIR}/{run.id}"
        folders += [folder, f"{folder}/eval"]
        files += [f"{folder}/{name}" for name in trained]
        files += [f"{folder}/eval/{name}" for name in EVAL_FILES]
    check_out_paths(out, "a grid", files=tuple(files), folders=tuple(folders))


def run_grid(
    grid: Grid,
    options: GridOptions,
    then: Callable[[list[dict[str, Any]]], None] | None = None,
) -> list[dict[str, Any]]:
    """Run the grid's (shard of) runs not yet in `out/results.jsonl`; returns all records, after
    `then(records)` (the tables: `commands.grid.publish`) while OUT is still held: one process
    at a time runs a grid in OUT (`train.lock.hold_folder`), held before anything there is read
    where it exists, else from when it is made."""
    out = options.out
    with ExitStack() as held:
        if out.is_dir():
            held.enter_context(hold_folder(out, "a grid"))
        check_out(out, options.resume)
        results = out / RESULTS
        # Everything already in `out` is checked before anything there is written.
        runs = shard_runs(grid.runs, options.shard)
        done = finished_runs(grid.name, runs, results)
        pending = [r for r in runs if r.id not in done]
        nproc = options.nproc or grid.spec.launch.nproc_per_node
        if any(timed(grid, r) for r in pending):  # a GPU this machine lacks: before any training
            check_device(grid.spec.bench.device, key="bench.device", file=str(grid.path))
        check_run_paths(out, pending, bool(pending) and grid.pretrain_checkpoint is None, nproc)
        finished = len(runs) - len(pending)
        # Where only trainings were under way (a kill before the first run finished), as
        # where runs finished: say it resumes, before anything runs (each training then says
        # the step it continues from).
        started = any((out / folder / LAST).is_file() for folder in started_folders(pending))
        if (finished or started) and options.progress:
            todo = ", ".join(r.id for r in pending) or "nothing"
            print(
                f"resuming grid {grid.name}: {finished} of {len(runs)} runs finished in {results}; "
                f"to run: {todo}",
                file=sys.stderr,
            )
        if pending and grid.pretrain_checkpoint is not None:
            from sparsekit.train.build import read_checkpoint

            read_checkpoint(grid.pretrain_checkpoint)  # a file that is no checkpoint fails here
        out.mkdir(parents=True, exist_ok=True)
        held.enter_context(hold_folder(out, "a grid"))
        remove_stale_temps_of_grid(out)
        atomic_write_text(out / "grid.toml", grid.path.read_text(encoding="utf-8"))
        cut_torn_tail(results)
        init = pretrained_checkpoint(grid, out, nproc) if pending else None
        bar = progress_bar(
            total=len(runs),
            initial=len(runs) - len(pending),
            desc=f"grid {grid.name}",
            unit="run",
            enabled=options.progress,
        )
        for run in pending:
            # Shown with the bar's next redraw: a forced one would print a line per run into a log
            # (a terminal sees the run's own training bar, named after it, meanwhile).
            bar.set_postfix_str(run.id, refresh=False)
            record = execute_run(run, grid, out, init, nproc, options.progress)
            append_result(results, record)
            bar.update(1)
            bar.write(summary_line(record))
        bar.close()
        records = of_this_grid(finished_records(results), grid, results)
        if then is not None:
            then(records)
        return records


def started_folders(pending: list[Run]) -> list[str]:
    """The folders, relative to OUT, where an earlier attempt may have begun the trainings of
    the `pending` runs: the pre-training's and theirs."""
    return [PRETRAIN_DIR, *(f"{RUNS_DIR}/{run.id}" for run in pending)]


def of_this_grid(records: list[dict[str, Any]], grid: Grid, path: Path) -> list[dict[str, Any]]:
    """The records of runs the grid still has. A row or seed removed from the grid file since
    its runs finished would otherwise stay in the tables (a removed seed in a row's mean); its
    lines stay in results.jsonl, and putting the row back tabulates them again.

    Where each row stands, which is the reference and its note are the grid file's as it is
    now (rows reordered, or another reference named, since a run finished keep their runs)."""
    runs = {run.id: run for run in grid.runs}
    stale = [r["run"] for r in records if r["run"] not in runs]
    if stale:
        shown = ", ".join(stale[:5]) + (f" and {len(stale) - 5} more" if len(stale) > 5 else "")
        print(
            f"warning: {path}: {shown} finished but the grid no longer has "
            f"{'them' if len(stale) > 1 else 'it'} (a row or seed removed); left out of the "
            "tables, kept in results.jsonl",
            file=sys.stderr,
        )
    return [
        {**r, "row_index": run.row_index, "reference": run.reference, "note": run.note}
        for r in records
        if (run := runs.get(r["run"])) is not None
    ]


def remove_stale_temps_of_grid(out: Path) -> None:
    """Delete the temporary files a killed attempt left in OUT, the pre-training and every run
    folder (with its evaluation): runs finished before the kill are not trained again, so
    training's own sweep would never reach theirs."""
    runs = sorted((out / RUNS_DIR).iterdir()) if (out / RUNS_DIR).is_dir() else []
    for folder in [out, out / PRETRAIN_DIR, *runs, *(run / "eval" for run in runs)]:
        remove_stale_temps(folder)


def finished_runs(name: str, runs: list[Run], path: Path) -> dict[str, dict[str, Any]]:
    """The finished runs in a grid's results file `path`, by id, once checked to be runs of
    grid `name` as `runs` configures them (`check_same_grid`, `check_finished_match`)."""
    done = {r["run"]: r for r in finished_records(path)}
    check_same_grid(name, done, path)
    check_finished_match(runs, done, path)
    return done


def check_same_grid(name: str, done: dict[str, dict[str, Any]], path: Path) -> None:
    """OUT holds this grid's runs, not another grid's: resuming there would overwrite its
    grid.toml and tables and mix the runs of two grids in one results.jsonl."""
    for run_id, record in done.items():
        if record.get("grid") is not None and record["grid"] != name:
            raise UserError(
                f"run {run_id!r} is of grid {record['grid']!r}, not of {name!r}; resume a grid "
                "in its own --out, or give a new --out",
                file=str(path),
                key=run_id,
            )


def check_finished_match(runs: list[Run], done: dict[str, dict[str, Any]], path: Path) -> None:
    """A finished run of an id must be this grid's run of that id, not a since-edited one."""
    for run in runs:
        record = done.get(run.id)
        if record is not None and record.get("config_sha") != run.config_sha:
            raise UserError(
                f"run {run.id!r} finished with another configuration (config "
                f"{record.get('config_sha')}, now {run.config_sha}); the grid or --set changed. "
                "Use a new --out, or remove its line to redo it",
                file=str(path),
                key=run.id,
            )


def pretrained_checkpoint(grid: Grid, out: Path, nproc: int) -> Path:
    """The grid's dense checkpoint, trained once into `out/pretrain/` (resumably) if needed."""
    if grid.pretrain_checkpoint is not None:
        return grid.pretrain_checkpoint
    assert grid.pretrain_recipe is not None  # load_grid guarantees one or the other
    folder = (out / PRETRAIN_DIR).resolve()
    check_same_recipe(folder, grid.pretrain_recipe)
    if not (folder / FINAL).is_file():
        print(f"pre-training {grid.pretrain_recipe.name} into {folder}", file=sys.stderr)
        train_recipe(grid.pretrain_recipe, folder, nproc)
    return folder / FINAL


# Recipe keys that name places on this machine (the checkpoint a row starts from, the scene
# cache), not what the run computes: a copied or moved grid folder resumes with other ones.
MACHINE_LOCAL = frozenset({*(f"train.{key}" for key in CHECKPOINT_KEYS), "data.cache_dir"})


def check_same_recipe(folder: Path, recipe: Recipe) -> None:
    """A run folder started by an earlier attempt must hold the same recipe (checkpoint and
    scene-cache paths aside), else resuming it would mix two configurations."""
    from sparsekit.train.same_run import first_difference, read_stored_recipe

    path = folder / "recipe.toml"
    if not path.is_file():
        return
    stored = read_stored_recipe(path, "delete the run folder to redo the run")
    if first_difference(stored, tomllib.loads(recipe.to_toml()), MACHINE_LOCAL) is not None:
        raise UserError(
            "this run folder holds another recipe (the grid or --set changed since it was "
            "started); delete the folder to redo the run, or restore the grid",
            file=str(path),
        )


def train_recipe(recipe: Recipe, folder: Path, nproc: int) -> Path:
    """Train into `folder`, continuing from its `last.pt` if an earlier attempt left one;
    under `torchrun` when `nproc` > 1."""
    check_enough_scenes(recipe, nproc)
    resume = (folder / LAST).is_file()
    if nproc <= 1:
        from sparsekit.train.loop import train

        return train(recipe, folder, resume=resume)
    folder.mkdir(parents=True, exist_ok=True)
    spec = folder / "run.toml"
    recipe.write(spec)
    command = [
        sys.executable, "-m", "torch.distributed.run", "--standalone",
        f"--nproc_per_node={nproc}", "-m", "sparsekit", "train", str(spec), "--out", str(folder),
        *(["--resume"] if resume else []),
    ]  # fmt: skip
    code = subprocess.run(command, check=False).returncode
    if code != 0:
        raise UserError(
            f"training under torchrun exited with status {code}; its output is above "
            f"(command: {' '.join(command)})",
            file=str(folder),
        )
    return folder / FINAL


def check_enough_scenes(recipe: Recipe, nproc: int) -> None:
    """Refuse a synthetic stream-order split that yields no full batch for `nproc` processes,
    before any process starts (under torchrun the trainer's own refusal would only show as a
    failed child). Asks the loader's own sampler, so clips that fill the slots pass."""
    from sparsekit.data.loader import StreamBatchSampler

    data, batch = recipe.data, recipe.train.batch_size
    if data.source != "synthetic" or data.order != "stream":
        return
    sampler = StreamBatchSampler(
        [data.frames_per_scene] * data.train_scenes,
        batch,
        seed=recipe.seed,
        world_size=nproc,
        clip_frames=data.clip_frames,
    )
    if len(sampler) == 0:
        unit = f"clips of {data.clip_frames} frames" if data.clip_frames else "scenes"
        raise UserError(
            f"{data.train_scenes} train scenes of {data.frames_per_scene} frames, as {unit}, "
            f"fill none of the {batch * nproc} stream slots (train.batch_size {batch} x {nproc} "
            "processes); raise data.train_scenes or lower the batch size or --nproc",
            file=recipe.source,
            key="data.train_scenes",
        )


def execute_run(
    run: Run, grid: Grid, out: Path, init: Path | None, nproc: int, progress: bool
) -> dict[str, Any]:
    """Fine-tune, evaluate and bench one run; returns its results record."""
    from sparsekit.eval.filters import SkippedBoxesWarning
    from sparsekit.train.evaluate import evaluate

    folder = (out / RUNS_DIR / run.id).resolve()
    recipe = run.recipe
    if init is not None:
        recipe = dataclasses.replace(
            recipe, train=dataclasses.replace(recipe.train, init=str(init))
        )
    check_same_recipe(folder, recipe)
    if recipe.train.threads:
        # Training sets these threads too, but a run resumed after its training finished
        # skips it: its evaluation and timing must still run under the run's own threads.
        import torch

        torch.set_num_threads(recipe.train.threads)
    start = time.monotonic()
    resumed = (folder / LAST).is_file()
    if not (folder / FINAL).is_file():  # written last: training of this run is complete
        train_recipe(recipe, folder, nproc)
    trained = time.monotonic()
    with warnings.catch_warnings():
        # Every run of a grid evaluates the same split and skips the same boxes: two such
        # lines per run would bury the runs' summaries (`sparsekit eval` of a run shows them).
        warnings.simplefilter("ignore", SkippedBoxesWarning)
        summary = evaluate(recipe, folder / FINAL, folder / "eval", progress=progress)
    evaluated = time.monotonic()
    bench = bench_run(run, grid.spec.bench, progress) if timed(grid, run) else None
    done = time.monotonic()
    return {
        "run": run.id,
        "row": run.row,
        "row_index": run.row_index,
        "seed": run.seed,
        "grid": grid.name,
        "reference": run.reference,
        "note": run.note,
        "strategy": run.strategy,
        "overrides": list(run.overrides),
        # token_recall is None where no val frame showed an object.
        "metrics": {k: None if summary[k] is None else float(summary[k]) for k in METRICS},
        "bench": bench,
        "seconds": {
            "train": round(trained - start, 2),
            "eval": round(evaluated - trained, 2),
            "bench": round(done - evaluated, 2),
            "total": round(done - start, 2),
        },
        "resumed": resumed,
        "checkpoint": str(folder / FINAL),
        "config_sha": run.config_sha,
        "finished_at": datetime.now(UTC).isoformat(timespec="seconds"),
        "host": socket.gethostname(),
    }


def timed(grid: Grid, run: Run) -> bool:
    """Whether the run is benched (`[bench] seeds`: only the runs of those seeds)."""
    return not grid.spec.bench.seeds or run.seed in grid.spec.bench.seeds


def bench_run(run: Run, spec: BenchSpec, progress: bool) -> dict[str, Any]:
    """Time the row's bench recipe interleaved with dense in one `measure` call (dense alone
    when the row is dense), so the speed-up compares numbers taken under the same noise."""
    import torch

    from sparsekit.bench.measure import measure

    threads = torch.get_num_threads()
    if spec.threads:
        torch.set_num_threads(spec.threads)
    try:
        recipes = [run.dense_bench]
        if anonymous(run.bench) != anonymous(run.dense_bench):
            recipes.append(run.bench)
        rows = measure(
            recipes,
            repeats=spec.repeats,
            warmup=spec.warmup,
            device=spec.device,
            progress=progress,
        )
    finally:
        torch.set_num_threads(threads)
    dense, mine = rows[0], rows[-1]
    return {
        "latency_ms": mine["latency_ms"],
        "dense_latency_ms": dense["latency_ms"],
        "speedup": round(dense["latency_ms"]["total"] / mine["latency_ms"]["total"], 4),
        "gflops": mine["gflops"],
        "dense_gflops": dense["gflops"],
        **{k: mine[k] for k in ("mkr", "query_keep", "buffer_bytes", "peak_mem_bytes")},
        **{k: mine[k] for k in ("repeats", "threads", "device")},
    }


def summary_line(record: dict[str, Any]) -> str:
    """One line per finished run: accuracy, speed, wall time."""
    m, b = record["metrics"], record["bench"]
    speed = f"{b['latency_ms']['total']:.1f} ms, {b['speedup']:.2f}x dense" if b else "not timed"
    recall = m.get("token_recall")
    kept = f"mkr {m['mkr']:.2f}" + (f" token recall {recall:.2f}" if recall is not None else "")
    return (
        f"{record['run']}: NDS {m['NDS']:.4f} mAP {m['mAP']:.4f} NDS_RA {m['NDS_RA']:.4f} "
        f"mAP_RA {m['mAP_RA']:.4f} NDS_RM {m['NDS_RM']:.4f} | {kept} | "
        f"{speed} | {record['seconds']['total']:.0f} s"
    )
