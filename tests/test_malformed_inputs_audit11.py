"""Malformed input, eleventh audit: a folder standing where `eval`, `relevance`, a grid or a
merge writes a file (or a file where a grid makes a folder) is refused before any work, not
met with a traceback at the end; an option value that starts with `-` is named with how to give
it; a pyramid scale too fine for a float, a sampling ring beyond any map, a weight decay that
does not decay, a table folder name that is a path, and a repeated timed seed are refused when
the recipe or grid is read; a loss that overflows before the first update says so instead of
blaming the learning rate; `viz --sample -1` is refused before the run is loaded. Every
refusal exits with 2 and prints one `error:` line naming the file or option, the key, the bad
value and what is valid."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from malformed import (
    BENCH,
    MICRO,
    RECORD,
    grid_file,
    refused,
    train_micro,
    usage_error,
)


def contents(folder: Path) -> dict[str, bytes | None]:
    """Every path below `folder` with its bytes (None for a folder)."""
    return {
        str(p.relative_to(folder)): p.read_bytes() if p.is_file() else None
        for p in sorted(folder.rglob("*"))
    }


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    """A one-step micro run folder; its scene cache lies beside it, in `cache/`."""
    return train_micro(tmp_path_factory.mktemp("trained"))


def cache_set(trained: Path) -> list[str]:
    return ["--set", f"data.cache_dir={trained.parent / 'cache'}"]


# --- a folder where a command writes a file -------------------------------------------------


@pytest.mark.parametrize("name", ["eval.json", "predictions.json", "gt.json"])
def test_eval_refuses_a_folder_where_it_writes_a_file_before_evaluating(
    cli, tmp_path, trained, name
):
    """Before: the whole split was evaluated, then a traceback (IsADirectoryError); with
    gt.json a folder, the new predictions.json was already written beside the old files."""
    out = tmp_path / "eval"
    (out / name).mkdir(parents=True)
    args = ["eval", str(MICRO), "--checkpoint", str(trained / "final.pt"), "--out", str(out)]
    assert refused(cli, *args, *cache_set(trained)) == (
        f"error: {out / name}: is a folder where the evaluation writes its {name}; move it "
        "away, or give a new --out"
    )
    assert contents(out) == {name: None}


@pytest.mark.parametrize("name", ["labels.json", "distances.npy", "cdf.png", "summary.json"])
def test_relevance_refuses_a_folder_where_it_writes_a_file_before_any_scene(
    cli, tmp_path, trained, name
):
    out = tmp_path / "rel"
    (out / name).mkdir(parents=True)
    args = ["relevance", str(MICRO), "--out", str(out), *cache_set(trained)]
    assert refused(cli, *args) == (
        f"error: {out / name}: is a folder where relevance writes its {name}; move it away, or "
        "give a new --out"
    )
    assert contents(out) == {name: None}


@pytest.mark.parametrize(
    ("made", "kind", "message"),
    [
        ("results.csv", "folder", "is a folder where a grid writes its results.csv"),
        ("results.md", "folder", "is a folder where a grid writes its results.md"),
        ("frontier.png", "folder", "is a folder where a grid writes its frontier.png"),
        ("grid.toml", "folder", "is a folder where a grid writes its grid.toml"),
        ("pretrain", "file", "is a file where a grid makes its pretrain folder"),
        ("pretrain/last.pt", "folder", "is a folder where a grid writes its last.pt"),
        ("runs", "file", "is a file where a grid makes its runs folder"),
        ("runs/dense-s0", "file", "is a file where a grid makes its dense-s0 folder"),
        ("runs/dense-s0/metrics.jsonl", "folder", "is a folder where a grid writes its metrics"),
        ("runs/dense-s0/eval", "file", "is a file where a grid makes its eval folder"),
        ("runs/dense-s0/eval/gt.json", "folder", "is a folder where a grid writes its gt.json"),
    ],
)
def test_a_grid_refuses_what_stands_where_it_writes_before_pretraining(
    cli, tmp_path, made, kind, message
):
    """Before: the grid pre-trained, trained, evaluated and timed its runs, then ended in a
    traceback (IsADirectoryError, FileExistsError) where it wrote there."""
    out = tmp_path / "out"
    path = out / made
    path.parent.mkdir(parents=True, exist_ok=True)
    path.mkdir() if kind == "folder" else path.write_text("mine\n", encoding="utf-8")
    before = contents(out)
    line = refused(cli, "grid", grid_file(tmp_path), "--out", str(out), "--resume", "--quiet")
    assert line.startswith(f"error: {path}: {message}"), line
    assert line.endswith("; move it away, or give a new --out")
    assert contents(out) == before


def test_a_merge_refuses_a_folder_where_it_writes_a_table_before_writing(cli, tmp_path):
    """Before: the merged results.jsonl was written, then a traceback at results.md, which
    kept the tables of the runs the output held before."""
    shard, out = tmp_path / "shard", tmp_path / "out"
    shard.mkdir()
    (shard / "results.jsonl").write_text(json.dumps(RECORD | {"bench": BENCH}) + "\n")
    (out / "results.md").mkdir(parents=True)
    assert refused(cli, "grid", "--merge", str(shard), "--out", str(out)) == (
        f"error: {out / 'results.md'}: is a folder where a grid writes its results.md; move it "
        "away, or give a new --out"
    )
    assert contents(out) == {"results.md": None}


# --- option values that start with '-' ------------------------------------------------------


@pytest.mark.parametrize(
    ("args", "option", "value"),
    [
        (["grid", "g.toml", "--list", "--shard", "-1/2"], "--shard", "-1/2"),
        (["grid", "g.toml", "--list", "--sha", "-1/2"], "--shard", "-1/2"),  # abbreviated
        (["relevance", "r.toml", "--out", "o", "--margin", "-1e3"], "--margin", "-1e3"),
        (["bench", "r.toml", "--sweep", "tokens", "--plot", "-x.png"], "--plot", "-x.png"),
    ],
)
def test_a_value_starting_with_a_dash_is_named_with_how_to_give_it(capsys, args, option, value):
    """Before: `--shard: expected one argument`, though one was given (argparse reads a value
    that starts with '-' and is no plain negative number as an option)."""
    command = args[0]
    assert usage_error(capsys, *args) == (
        f"error: {option}: the value {value!r} starts with '-' and reads as an option; write "
        f"{option}={value} to give it as the value; see `sparsekit {command} --help`"
    )


def test_an_option_followed_by_another_option_still_lacks_its_value(capsys):
    assert usage_error(capsys, "grid", "g.toml", "--shard", "--list") == (
        "error: --shard: expected one argument; see `sparsekit grid --help`"
    )


def test_the_value_given_with_an_equals_sign_is_then_checked(cli):
    assert refused(cli, "grid", "g.toml", "--list", "--shard=-1/2") == (
        "error: --shard: '-1/2' is not I/N with 0 <= I < N; write e.g. 0/4"
    )


# --- recipe values read too late or not at all ----------------------------------------------


@pytest.mark.parametrize(
    ("setting", "message"),
    [
        # 2^-1074: the pyramid pooled by 1 / scale = inf; before, an OverflowError traceback.
        (
            "model.fpn_scales=[5e-324]",
            "model.fpn_scales: [5e-324] has a level 4.94066e-324 coarser than any token grid; "
            "use scales of at least 1/65,536 (2^-16)",
        ),
        (
            "model.fpn_scales=[1.0, 7.62939453125e-06]",  # 2^-17
            "model.fpn_scales: [1.0, 7.62939453125e-06] has a level 7.62939e-06 coarser than "
            "any token grid",
        ),
        # Before: the upsampling factor written out as a 308-digit integer.
        (
            "model.fpn_scales=[8.98846567431158e307]",  # 2^1023
            "model.fpn_scales: [8.98846567431158e+307] upsamples by 8.98847e+307, halving vit.dim "
            "32 at each doubling; use scales up to 32",
        ),
        # Before: accepted; training stopped after its first step with NaN gradients, blaming
        # train.lr.
        (
            "model.decoder.offset_scale=1e300",
            "model.decoder.offset_scale: 1e+300 is beyond any map; give metres of at most "
            "1,000,000, e.g. 1.0",
        ),
        (
            "model.decoder.offset_scale=-2e6",
            "model.decoder.offset_scale: -2000000.0 is beyond any map",
        ),
        # AdamW's decay multiplies each weight by 1 - lr * wd = 1 - 4e-4 * 5000 = -1 a step.
        (
            "train.weight_decay=5000",
            "train.weight_decay: 5000 at lr 0.0004 scales the weights by 1 - lr * weight_decay "
            "= -1 a step, which does not decay them; keep lr * weight_decay at most 1",
        ),
        # Before: `root / "/etc"` is /etc, and `..` the root's parent: the tables read from there.
        (
            'data.nuscenes_version="/etc"',
            "data.nuscenes_version: '/etc' is not a table folder name; give the name of the "
            "folder inside data.nuscenes_root that holds the tables, e.g. v1.0-mini",
        ),
        ('data.nuscenes_version=".."', "data.nuscenes_version: '..' is not a table folder name"),
        (
            'data.nuscenes_version="v1.0-mini/x"',
            "data.nuscenes_version: 'v1.0-mini/x' is not a table folder name",
        ),
        ('data.nuscenes_version=""', "data.nuscenes_version: '' is not a table folder name"),
    ],
)
def test_a_value_no_detector_or_dataset_can_use_is_refused_by_check(cli, setting, message):
    line = refused(cli, "check", str(MICRO), "--set", setting)
    assert line.startswith(f"error: {MICRO} (--set {setting}): {message}"), line


@pytest.mark.parametrize(
    "setting",
    [
        "model.fpn_scales=[1.52587890625e-05]",  # 2^-16, the finest allowed
        "model.fpn_scales=[32.0]",  # up to the largest power of two dividing vit.dim 32
        "model.decoder.offset_scale=-1e6",
        "train.weight_decay=2500",  # lr * wd = 1: the weights are zeroed, not grown
        'data.nuscenes_version="v1.0-trainval"',
    ],
)
def test_the_values_at_those_bounds_still_pass(cli, setting):
    code, _, err = cli("check", str(MICRO), "--set", setting)
    assert code == 0, err


def test_a_loss_weight_that_overflows_before_the_first_update_does_not_blame_the_lr(
    cli, tmp_path, trained
):
    """The focal term times 1e300 is inf in float32 at step 0, before any update: before, the
    line advised lowering train.lr, which no update had used yet."""
    out = tmp_path / "run"
    sets = ["--set", "model.loss.cls_weight=1e300", *cache_set(trained)]
    assert refused(cli, "train", str(MICRO), "--out", str(out), *sets) == (
        f"error: {out}: loss: loss is inf at step 0 (its term layer0.cls is inf), before any "
        "update (so not from train.lr); no checkpoint was written before; lower the weight of "
        "that loss ([model.loss] or the strategy's), or look for values in the data that are "
        "not finite"
    )


def test_a_repeated_timed_seed_is_refused(cli, tmp_path):
    """Before: `[bench] seeds = [0, 0]` (for [0, 1]) timed seed 0 alone, silently."""
    path = Path(grid_file(tmp_path))
    text = path.read_text(encoding="utf-8").replace("[bench]\n", "[bench]\nseeds = [0, 0]\n")
    path.write_text(text, encoding="utf-8")
    assert refused(cli, "grid", str(path), "--list") == (
        f"error: {path}: bench.seeds: [0, 0] repeats a seed; give each once"
    )


def test_a_negative_viz_sample_is_refused_before_the_run_is_loaded(cli, tmp_path):
    """Before: the detector was built, its weights loaded and the validation split generated
    (minutes for a full recipe) before `--sample -1` was found outside it."""
    run = tmp_path / "run"
    run.mkdir()  # no recipe.toml, no checkpoint: loading the run would be refused first
    args = ["viz", str(run), "--sample", "-1", "--out", str(tmp_path / "v")]
    assert refused(cli, *args) == (
        "error: --sample: -1 is negative; use a position in the validation split, 0 or more"
    )
