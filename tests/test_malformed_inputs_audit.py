"""Malformed input on the command line: every case exits with 2 and one line naming the
field, before any work starts, and nothing already written is lost."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from malformed import BOX, MICRO, TINY, export_dataset, one_error_line, recipe

# --- recipe values --------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("override", "field"),
    [
        ("train.lr=nan", "train.lr"),
        ("train.lr=inf", "train.lr"),
        ("train.weight_decay=-inf", "train.weight_decay"),
        ("model.pc_range=[nan, -51.2, -5.0, 51.2, 51.2, 3.0]", "model.pc_range[0]"),
    ],
)
def test_a_non_finite_number_is_refused(cli, tmp_path, override, field):
    code, _, err = cli("check", recipe(tmp_path), "--set", override)
    assert code == 2
    assert f"{field}: got " in one_error_line(err) and "expected a finite number" in err


def test_an_integer_beyond_64_bits_is_refused(cli, tmp_path):
    code, _, err = cli("check", recipe(tmp_path), "--set", "train.steps=99999999999999999999")
    assert code == 2 and "train.steps: 99999999999999999999 does not fit" in one_error_line(err)


@pytest.mark.parametrize(
    ("override", "field"),
    [("model.image_size=[128]", "model.image_size"), ("data.augment.scale=[1.0]", "scale")],
)
def test_a_fixed_length_array_of_the_wrong_length_is_refused(cli, tmp_path, override, field):
    code, _, err = cli("check", recipe(tmp_path), "--set", override)
    assert code == 2
    assert f"{field}: got an array" in one_error_line(err) and "an array of 2 values" in err


@pytest.mark.parametrize(
    ("override", "field"),
    [("seed=-1", "seed"), ("seed=9223372036854775807", "seed"), ("data.seed=-3", "data.seed")],
)
def test_a_seed_outside_32_bits_is_refused_before_training(cli, tmp_path, override, field):
    out = tmp_path / "run"
    code, _, err = cli("train", recipe(tmp_path), "--out", str(out), "--set", override)
    assert code == 2 and f"{field}: " in one_error_line(err) and "outside [0, 4294967295]" in err
    assert not out.exists()


@pytest.mark.parametrize("key", ["threads", "workers"])
def test_absurd_thread_and_worker_counts_are_refused(cli, tmp_path, key):
    code, _, err = cli("check", recipe(tmp_path), "--set", f"train.{key}=100000000000")
    assert code == 2 and f"train.{key}: 100000000000 is too many" in one_error_line(err)


# --- grids and their outputs ----------------------------------------------------------------

RECORD = '{"run": "dense-s0", "row": "dense", "row_index": 0, "seed": 0}'


def grid_file(tmp_path: Path, seeds: str = "[0]") -> str:
    path = tmp_path / "grid.toml"
    path.write_text(
        f'recipe = "{MICRO}"\nseeds = {seeds}\n[pretrain]\nrecipe = "{MICRO}"\n'
        f'[bench]\nrecipe = "{MICRO}"\n[[rows]]\nname = "dense"\n',
        encoding="utf-8",
    )
    return str(path)


def test_a_negative_grid_seed_is_refused_before_any_run(cli, tmp_path):
    code, _, err = cli("grid", grid_file(tmp_path, "[0, -1]"), "--list")
    assert code == 2 and "seeds[1]: -1 is outside" in one_error_line(err)


def test_resuming_over_a_corrupt_results_line_keeps_the_old_grid_file(cli, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "grid.toml").write_text("# the grid this output was made with\n")
    (out / "results.jsonl").write_text(f'{RECORD}\n{{"run": "x", tr\n{RECORD}\n')
    code, _, err = cli("grid", grid_file(tmp_path), "--out", str(out), "--resume", "--quiet")
    assert code == 2 and "results.jsonl: line 2 is not JSON" in one_error_line(err)
    assert (out / "grid.toml").read_text() == "# the grid this output was made with\n"


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b"\xff\xfe\n", "cannot read (UnicodeDecodeError)"),
        (b'{"run": ["a"], "row": "dense"}\n', "line 1: run is ['a']"),
        (b'{"run": "dense-s0", "row": "dense", "row_index": "x"}\n', "line 1: row_index is 'x'"),
        (b'{"run": "dense-s0"}\n', "line 1 is not a run record (no 'row')"),
    ],
)
def test_a_results_file_that_grid_did_not_write_is_named(cli, tmp_path, content, message):
    out = tmp_path / "out"
    out.mkdir()
    (out / "results.jsonl").write_bytes(content)
    code, _, err = cli("grid", grid_file(tmp_path), "--out", str(out), "--list")
    assert code == 2 and message in one_error_line(err) and "results.jsonl" in err


def test_a_complete_last_record_without_its_newline_is_kept(tmp_path):
    from sparsekit.grid.results import append_result, read_results

    path = tmp_path / "results.jsonl"
    path.write_text(RECORD)  # hand-edited: the editor dropped the final newline
    append_result(path, {"run": "b-s0", "row": "b"})
    assert [r["run"] for r in read_results(path)] == ["dense-s0", "b-s0"]


@pytest.mark.parametrize("merging", [False, True])
def test_an_out_that_is_a_file_is_refused(cli, tmp_path, merging):
    out = tmp_path / "out"
    out.write_text("not a folder")
    if merging:
        shard = tmp_path / "shard"
        shard.mkdir()
        (shard / "results.jsonl").write_text(RECORD + "\n")
        args = ["--merge", str(shard)]
    else:
        args = [grid_file(tmp_path), "--quiet"]
    code, _, err = cli("grid", *args, "--out", str(out))
    assert code == 2 and "exists and is not a folder" in one_error_line(err)
    assert out.read_text() == "not a folder"


def test_merging_records_without_a_row_is_refused_before_writing(cli, tmp_path):
    shard = tmp_path / "shard"
    shard.mkdir()
    (shard / "results.jsonl").write_text('{"run": "dense-s0"}\n')
    code, _, err = cli("grid", "--merge", str(shard), "--out", str(tmp_path / "m"))
    assert code == 2 and "no 'row'" in one_error_line(err)
    assert not (tmp_path / "m").exists()


# --- checkpoints and run folders ------------------------------------------------------------


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ([1, 2, 3], "holds a list, not a checkpoint"),
        ("tensor", "holds a Tensor, not a checkpoint"),
        ({"model": [1, 2]}, "model: holds a list, not a state dict"),
        ({"model": {"anchors": "zeros"}}, "anchors: holds a str, not a tensor"),
    ],
)
def test_a_checkpoint_that_is_not_a_state_dict_is_named(cli, tmp_path, content, message):
    import torch

    path = tmp_path / "c.pt"
    torch.save(torch.zeros(3) if content == "tensor" else content, path)
    code, _, err = cli("eval", recipe(tmp_path), "--checkpoint", str(path), "--out", "unused")
    assert code == 2 and f"c.pt: {message}" in one_error_line(err)


def test_training_into_a_trained_run_without_resume_keeps_its_weights(cli, tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    (out / "final.pt").write_bytes(b"weights")
    (out / "recipe.toml").write_text("# the run's recipe\n")
    code, _, err = cli("train", recipe(tmp_path), "--out", str(out))
    assert code == 2 and "holds a trained run (final.pt)" in one_error_line(err)
    assert (out / "final.pt").read_bytes() == b"weights"
    assert (out / "recipe.toml").read_text() == "# the run's recipe\n"


# --- command-line options -------------------------------------------------------------------


@pytest.mark.parametrize(
    ("args", "field"),
    [
        (["bench", "{recipe}", "--threads", "-1"], "--threads"),
        (["bench", "{recipe}", "--device", "foo"], "--device"),
        (["relevance", "{recipe}", "--out", "unused", "--margin", "nan"], "--margin"),
        (["viz", "unused", "--sample", "0", "--out", "unused", "--score", "nan"], "--score"),
        (["metrics", "--gt", "g.json", "--pred", "p.json", "--ra-radius", "nan"], "--ra-radius"),
        (["data", "prepare", "{recipe}", "--workers", "-3"], "--workers"),
    ],
)
def test_a_bad_option_value_is_named_before_any_work(cli, tmp_path, args, field):
    path = recipe(tmp_path)
    code, _, err = cli(*[a.replace("{recipe}", path) for a in args])
    assert code == 2 and one_error_line(err).startswith(f"error: {field}: ")


def test_export_refuses_to_overwrite_a_dataset(cli, tmp_path):
    tables = tmp_path / "ds" / "v1.0-mini"
    tables.mkdir(parents=True)
    (tables / "scene.json").write_text("[]")
    code, _, err = cli("data", "export", recipe(tmp_path), "--out", str(tmp_path / "ds"))
    assert code == 2 and "already holds v1.0-mini" in one_error_line(err)
    assert (tables / "scene.json").read_text() == "[]"


# --- nuScenes tables ------------------------------------------------------------------------


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    """A one-frame nuScenes export of the synthetic world (train and val scene)."""
    return export_dataset(tmp_path_factory.mktemp("nuscenes"))


def spoil_first(table: str, change):
    def spoil(tables: Path) -> None:
        path = tables / f"{table}.json"
        rows = json.loads(path.read_text())
        change(rows)
        path.write_text(json.dumps(rows))

    return spoil


def link_back(rows: list) -> None:
    rows[1]["next"] = rows[0]["token"]  # the second sample of the train scene loops back


@pytest.mark.parametrize(
    ("spoil", "table", "message"),
    [
        (spoil_first("sample", lambda r: r.__setitem__(0, 7)), "sample", "sample[0]: got int"),
        (spoil_first("sensor", lambda r: r[0].pop("channel")), "sensor", ".channel: missing"),
        (
            spoil_first("sample_annotation", lambda r: r[0].__setitem__("rotation", [1, 0, 0])),
            "sample_annotation",
            ".rotation: got [1, 0, 0]; expected a non-zero quaternion",
        ),
        (
            spoil_first("sample_annotation", lambda r: r[0].__setitem__("num_lidar_pts", "x")),
            "sample_annotation",
            ".num_lidar_pts: got 'x'; expected a count",
        ),
        # The devkit's evaluation reads both counts of every annotation: read as 0, a missing
        # count had dropped the box from training and evaluation without a word.
        (
            spoil_first("sample_annotation", lambda r: r[0].pop("num_lidar_pts")),
            "sample_annotation",
            ".num_lidar_pts: missing",
        ),
        (
            spoil_first("sample_annotation", lambda r: r[-1].pop("num_radar_pts")),
            "sample_annotation",
            ".num_radar_pts: missing",
        ),
        (
            spoil_first("sample", lambda r: r[0].__setitem__("timestamp", "noon")),
            "sample",
            ".timestamp: got 'noon'",
        ),
        (spoil_first("sample", link_back), "sample", "next links of scene"),
        (
            spoil_first(
                "calibrated_sensor", lambda r: [c.__setitem__("camera_intrinsic", [1]) for c in r]
            ),
            "calibrated_sensor",
            "camera_intrinsic [1] is not a 3x3 matrix",
        ),
    ],
)
def test_a_malformed_nuscenes_table_is_named(cli, tmp_path, dataset, spoil, table, message):
    root = tmp_path / "ds"
    shutil.copytree(dataset, root)
    spoil(root / "v1.0-mini")
    nuscenes = ["--set", "data.source=nuscenes", "--set", f"data.nuscenes_root={root}"]
    code, _, err = cli("data", "prepare", str(TINY), *nuscenes)
    line = one_error_line(err)
    assert code == 2 and f"{table}.json: " in line and message in line


# --- box files ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("extra", "field", "message"),
    [
        ({"results": {"s1": [BOX | {"num_pts": -5}]}}, "results.s1[0].num_pts", "a count"),
        ({"results": {"s1": [BOX | {"num_pts": 1e300}]}}, "results.s1[0].num_pts", "a count"),
        (
            {
                "bike_racks": {
                    "s1": [
                        {k: BOX[k] for k in ("translation", "size")} | {"rotation": [0, 0, 0, 0]}
                    ]
                }
            },
            "bike_racks.s1[0].rotation",
            "non-zero quaternion",
        ),
    ],
)
def test_a_bad_ground_truth_value_is_named(cli, tmp_path, extra, field, message):
    gt = {"meta": {}, "results": {"s1": [BOX]}} | extra
    pred = {"meta": {}, "results": {"s1": [BOX | {"detection_score": 0.5}]}}
    (tmp_path / "gt.json").write_text(json.dumps(gt))
    (tmp_path / "pred.json").write_text(json.dumps(pred))
    code, _, err = cli(
        "metrics", "--gt", str(tmp_path / "gt.json"), "--pred", str(tmp_path / "pred.json")
    )
    assert code == 2 and f"gt.json: {field}: " in one_error_line(err) and message in err
