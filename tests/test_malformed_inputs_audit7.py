"""Malformed input on the command line, seventh audit: model keys whose values build no
detector or train a wrong one (an upsampling the backbone width cannot halve, more image
queries than tokens, a RoPE base that makes no frequencies, negative loss weights, more boxes
than a submission may hold, a detection range beyond any map), grid keys that the grid itself
overrides (a row's `init`, `seed` or `name`), spoilt numbers in a grid's results.jsonl, a
training log that is not UTF-8 and submission messages that did not say what is valid. Every
case exits with 2 and prints one `error:` line naming the file, the key and what is valid."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from malformed import BENCH, BOX, MICRO, RECORD, grid_file, refused, train_micro

HUGE = 10**400  # an integer JSON holds and no float does


# --- [model] keys ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("setting", "key", "message"),
    [
        # Before: a ValueError traceback from the pyramid ("in_dim: 32 cannot be halved").
        (
            "model.fpn_scales=[1024]",
            "model.fpn_scales",
            "[1024.0] upsamples by 1024, halving vit.dim 32 at each doubling; use scales up to "
            "32 (the largest power of two dividing vit.dim)",
        ),
        # Before: a ValueError traceback from the detector's constructor.
        (
            "model.decoder.image_queries=300",
            "model.decoder.image_queries",
            "300 exceeds the 288 image tokens a sample has (6 views of 4x12); use at most that "
            "many",
        ),
        # Before: accepted; training died in the matcher ("matrix contains invalid numeric
        # entries") on the NaN positions.
        (
            "model.vit.rope_theta=0",
            "model.vit.rope_theta",
            "0.0 is not a frequency base above 1; use e.g. 10000",
        ),
        (
            "model.pc_range=[-1e308,-1e308,-5,1e308,1e308,3]",
            "model.pc_range",
            "[-1e+308, -1e+308, -5.0, 1e+308, 1e+308, 3.0] has a bound beyond any map; give "
            "metres of magnitude at most 1,000,000",
        ),
        # Before: accepted and trained silently wrong (a negative or exploding loss, an MLP
        # of width 0).
        (
            "model.loss.focal_alpha=-3",
            "model.loss.focal_alpha",
            "-3.0 is outside [0, 1] (the weight of positives, 1 - alpha that of negatives); use "
            "e.g. 0.25",
        ),
        (
            "model.loss.focal_gamma=-2",
            "model.loss.focal_gamma",
            "-2.0 is negative (it would weigh the easy examples most); use 0 or more, e.g. 2",
        ),
        (
            "model.loss.code_weights=[-1,1,1,1,1,1,1,1,1,1]",
            "model.loss.code_weights",
            "[-1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0] has a negative weight; use "
            "weights >= 0",
        ),
        (
            "model.vit.mlp_ratio=1e-9",
            "model.vit.mlp_ratio",
            "1e-09 gives the MLP a hidden width of 0 (dim 32 times the ratio); use a ratio of "
            "at least 1 / dim, e.g. 4",
        ),
        # Before: accepted; eval ran the whole split and then refused its own predictions.json
        # ("600 boxes; at most 500 per sample"), leaving it and gt.json behind.
        (
            "model.max_boxes=501",
            "model.max_boxes",
            "501 is outside [1, 500]; nuScenes allows up to 500 boxes per sample",
        ),
    ],
)
def test_a_model_value_that_builds_no_sound_detector_is_named(cli, tmp_path, setting, key, message):
    sets = ["--set", setting]
    if "image_queries" in setting:
        sets += ["--set", "model.decoder.num_init_queries=400"]
    assert refused(cli, "check", str(MICRO), *sets) == (
        f"error: {MICRO} (--set {setting}): {key}: {message}"
    )


def test_the_largest_valid_values_still_pass(cli):
    sets = ["model.max_boxes=500", "model.fpn_scales=[32]", "model.loss.focal_alpha=1"]
    sets += ["model.decoder.num_init_queries=400", "model.decoder.image_queries=288"]
    sets += ["model.vit.rope = false", "model.vit.rope_theta=0"]  # unread without RoPE
    code, _, err = cli("check", str(MICRO), *[a for s in sets for a in ("--set", s)])
    assert code == 0, err


def test_eval_refuses_too_many_boxes_before_writing_anything(cli, tmp_path):
    out = tmp_path / "eval"
    line = refused(
        cli, "eval", str(MICRO), "--checkpoint", "c.pt", "--out", str(out),
        "--set", "model.max_boxes=600",
    )  # fmt: skip
    assert line.startswith(f"error: {MICRO} (--set model.max_boxes=600): model.max_boxes: ")
    assert not out.exists()


# --- grid keys the grid sets itself ---------------------------------------------------------


INIT = (
    "which the grid sets in every run itself: each fine-tunes from the pre-trained checkpoint "
    "(and backbone_init goes unread); give the weights as pretrain.checkpoint"
)
SEED = (
    "which the grid sets in every run itself: each takes one of the grid's seeds; list them "
    "there, e.g. seeds = [0, 1]"
)


@pytest.mark.parametrize(
    ("rows", "key", "message"),
    [
        # Before: listed among the row's changes (`train.init="other.pt"`) and then trained from
        # the pre-trained checkpoint all the same.
        (
            '[[rows]]\nname = "a"\nfinetune = { init = "other.pt" }\n',
            "rows[0].finetune.init",
            f"'other.pt' for train.init, {INIT}",
        ),
        (
            '[[rows]]\nname = "a"\n[finetune]\nbackbone_init = "eva.pt"\n',
            "finetune.backbone_init",
            f"'eva.pt' for train.backbone_init, {INIT}",
        ),
        # Before: every run trained at its seed from `seeds`, under its ROW-sSEED name.
        ('[[rows]]\nname = "a"\nset = ["seed=5"]\n', "rows[0].set", f"'seed=5' sets seed, {SEED}"),
        (
            '[[rows]]\nname = "a"\nset = ["train={ init = \\"a.pt\\", steps = 3 }"]\n',
            "rows[0].set",
            f"'train={{ init = \"a.pt\", steps = 3 }}' sets train.init, {INIT}",
        ),
        (
            '[[rows]]\nname = "a"\nset = ["name=\\"b\\""]\n',
            "rows[0].set",
            "'name=\"b\"' sets name, which the grid sets in every run itself: each is named "
            "ROW-sSEED; rename the row instead",
        ),
    ],
)
def test_a_row_value_the_grid_overrides_is_refused(cli, tmp_path, rows, key, message):
    path = grid_file(tmp_path, rows=rows)
    assert refused(cli, "grid", path, "--list") == f"error: {path}: {key}: {message}"


def test_a_seed_for_every_run_is_refused_from_the_grid_and_the_command_line(cli, tmp_path):
    path = grid_file(tmp_path, top='set = ["seed=2"]\n')
    assert refused(cli, "grid", path, "--list") == f"error: {path}: set: 'seed=2' sets seed, {SEED}"
    path = grid_file(tmp_path)
    assert refused(cli, "grid", path, "--list", "--set", "seed=4") == (
        f"error: --set: 'seed=4' sets seed, {SEED}"
    )


def test_a_grid_set_may_still_start_the_pretraining_from_weights(cli, tmp_path):
    """The grid's `set` reaches the pre-training too, which does read `train.init`."""
    path = grid_file(tmp_path, top='set = ["train.steps=2"]\n')
    code, out, err = cli("grid", path, "--list", "--set", "train.lr=1e-4")
    assert code == 0 and "dense-s0" in out, err


# --- results.jsonl --------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("line", "message"),
    [
        # Before: an OverflowError traceback from the tables (`float(bench["gflops"]...)`).
        (
            json.dumps(RECORD | {"bench": BENCH | {"gflops": {"total": HUGE}}}),
            f"bench.gflops.total is {HUGE}; a timed run record has a finite number there",
        ),
        (
            json.dumps(RECORD | {"strategy": {"name": "dense", "tkr": HUGE}}),
            f"strategy.tkr is {HUGE}; a run record has a finite number there",
        ),
        (
            json.dumps(RECORD | {"metrics": {"mAP": HUGE}}),
            f"metrics.mAP is {HUGE}; a run record has a number there",
        ),
        # Before: tabulated as "nan" or "infx".
        (
            json.dumps(RECORD | {"bench": BENCH | {"speedup": 1.25}}).replace("1.25", "Infinity"),
            "bench.speedup is inf; a timed run record has a finite number there",
        ),
        (
            json.dumps(RECORD | {"strategy": {"name": "dense", "tkr": 0.5}}).replace("0.5", "NaN"),
            "strategy.tkr is nan; a run record has a finite number there",
        ),
    ],
)
def test_a_record_number_the_tables_cannot_use_keeps_the_merged_output(
    cli, tmp_path, line, message
):
    shard, out = tmp_path / "shard", tmp_path / "out"
    shard.mkdir()
    out.mkdir()
    (shard / "results.jsonl").write_text(line + "\n")
    before = json.dumps(RECORD | {"run": "old-s0", "row": "old"}) + "\n"
    (out / "results.jsonl").write_text(before)
    error = refused(cli, "grid", "--merge", str(shard), "--out", str(out))
    assert error.startswith(f"error: {shard / 'results.jsonl'}: line 1: {message}"), error
    assert (out / "results.jsonl").read_text() == before
    assert sorted(p.name for p in out.iterdir()) == ["results.jsonl"]


def test_a_metric_a_run_could_not_compute_is_still_merged(cli, tmp_path):
    """NaN is what the evaluation writes for a metric without data: not an error."""
    shard = tmp_path / "shard"
    shard.mkdir()
    line = json.dumps(RECORD | {"metrics": {"NDS_RM": 0.5}}).replace("0.5", "NaN")
    (shard / "results.jsonl").write_text(line + "\n")
    code, _, err = cli("grid", "--merge", str(shard), "--out", str(tmp_path / "out"))
    assert code == 0, err


# --- a run folder's training log ------------------------------------------------------------


def test_resuming_over_a_log_that_is_not_utf8_is_named_and_keeps_it(cli, capsys, tmp_path):
    """Before: a UnicodeDecodeError traceback while the log was trimmed."""
    run = train_micro(tmp_path)
    capsys.readouterr()  # the first training's progress
    log = run / "metrics.jsonl"
    log.write_bytes(log.read_bytes() + b'{"step": 1, "note": "\xff"}\n')
    before = {p.name: p.read_bytes() for p in run.iterdir()}
    cache = f"data.cache_dir={tmp_path / 'cache'}"
    line = refused(cli, "train", str(MICRO), "--out", str(run), "--resume", "--set", cache)
    assert line.startswith(f"error: {log}: cannot read the training log (byte 0xff at line 2 ")
    assert line.endswith(
        "is no UTF-8 character); metrics.jsonl holds the JSON lines `sparsekit train` writes: "
        "remove that line (or the file) and resume"
    )
    assert {p.name: p.read_bytes() for p in run.iterdir()} == before


def test_resuming_over_a_log_line_with_an_endless_integer_drops_that_line(cli, tmp_path):
    """Before: a ValueError traceback (more digits than Python converts)."""
    run = train_micro(tmp_path)
    log = run / "metrics.jsonl"
    kept = log.read_text()
    log.write_text(kept + '{"step": ' + "9" * 5000 + "}\n")
    cache = f"data.cache_dir={tmp_path / 'cache'}"
    code, _, err = cli("train", str(MICRO), "--out", str(run), "--resume", "--set", cache)
    assert code == 0, err
    assert log.read_text() == kept


# --- submission files -----------------------------------------------------------------------


def metrics_files(tmp_path: Path, pred: dict) -> tuple[str, str]:
    gt = {"meta": {}, "results": {"s1": [BOX]}}
    (tmp_path / "gt.json").write_text(json.dumps(gt))
    (tmp_path / "pred.json").write_text(json.dumps(pred))
    return str(tmp_path / "gt.json"), str(tmp_path / "pred.json")


def test_a_box_under_another_sample_says_which_token_it_needs(cli, tmp_path):
    box = BOX | {"detection_score": 0.5, "sample_token": 5}
    gt, pred = metrics_files(tmp_path, {"meta": {}, "results": {"s1": [box]}})
    assert refused(cli, "metrics", "--gt", gt, "--pred", pred) == (
        f"error: {pred}: results.s1[0].sample_token: 5 does not match the sample it is listed "
        "under; give 's1'"
    )


def test_a_meta_that_is_no_object_is_named_with_its_value(cli, tmp_path):
    box = BOX | {"detection_score": 0.5}
    gt, pred = metrics_files(tmp_path, {"meta": ["use_camera"], "results": {"s1": [box]}})
    assert refused(cli, "metrics", "--gt", gt, "--pred", pred) == (
        f"error: {pred}: meta: got list ['use_camera']; expected an object, e.g. "
        '{"use_camera": true}'
    )


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("detection_score", True, "expected a number, got True"),
        ("detection_name", ["car"], "unknown value ['car']; valid: car, truck"),
        ("attribute_name", None, 'unknown value None; valid: "" or pedestrian.moving'),
        ("translation", [[1], [2], [3]], "expected a list of 3 numbers, got [[1], [2], [3]]"),
    ],
)
def test_a_box_field_of_an_odd_json_type_is_named(cli, tmp_path, field, value, message):
    box = BOX | {"detection_score": 0.5, field: value}
    gt, pred = metrics_files(tmp_path, {"meta": {}, "results": {"s1": [box]}})
    line = refused(cli, "metrics", "--gt", gt, "--pred", pred)
    assert line.startswith(f"error: {pred}: results.s1[0].{field}: {message}"), line
