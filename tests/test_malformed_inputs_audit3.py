"""Malformed input, third audit: submissions and ground truth for `sparsekit metrics`, shard
outputs for `sparsekit grid --merge`, checkpoints for `sparsekit eval` and `sparsekit viz`.
Every case exits with 2 and one line naming the file, the field and the bad value, or (where
the input is valid after all) gives the result the devkit gives."""

from __future__ import annotations

import json
import math
import pickle
from pathlib import Path
from typing import Any

import pytest
from malformed import MICRO, one_error_line

# --- box files ------------------------------------------------------------------------------


def box(token: str = "a", yaw: float = 0.0, score: float | None = None, **extra: Any) -> dict:
    b = {
        "sample_token": token,
        "translation": [1.0, 0.0, 1.0],
        "size": [2.0, 4.0, 1.5],
        "rotation": [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)],
        "velocity": [0.0, 0.0],
        "detection_name": "car",
        "attribute_name": "",
    }
    if score is not None:
        b["detection_score"] = score
    return b | extra


POSE = {"translation": [0.0, 0.0, 0.0], "rotation": [1.0, 0.0, 0.0, 0.0]}


def files() -> tuple[dict, dict]:
    """A ground truth of two samples (one box, none) and a perfect submission of them."""
    gt = {"meta": {}, "results": {"a": [box(num_pts=3)], "b": []}, "ego_poses": {"a": POSE}}
    gt["ego_poses"]["b"] = POSE
    pred = {"meta": {"use_camera": True}, "results": {"a": [box(score=0.5)], "b": []}}
    return gt, pred


def metrics(cli, tmp_path: Path, gt: dict | str, pred: dict | str) -> tuple[int, str, str]:
    """`sparsekit metrics --json` of the files; a str is written as the file's raw text."""
    paths = []
    for name, content in (("gt.json", gt), ("pred.json", pred)):
        path = tmp_path / name
        path.write_text(content if isinstance(content, str) else json.dumps(content))
        paths.append(str(path))
    return cli("metrics", "--gt", paths[0], "--pred", paths[1], "--json")


def refused(cli, tmp_path: Path, gt, pred, file: str, key: str) -> str:
    """The message of the one error line, which names `file` and `key`."""
    code, out, err = metrics(cli, tmp_path, gt, pred)
    line = one_error_line(err)
    prefix = f"error: {tmp_path / file}: {key}: " if key else f"error: {tmp_path / file}: "
    assert code == 2 and out == "" and line.startswith(prefix), line
    return line.removeprefix(prefix)


HUGE = 10**400  # an integer JSON holds and no float does


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("translation", [HUGE, 0.0, 1.0]),
        ("size", [2.0, HUGE, 1.5]),
        ("rotation", [1.0, 0.0, 0.0, HUGE]),
        ("velocity", [HUGE, 0.0]),
        ("detection_score", HUGE),
        ("ego_translation", [HUGE, 0.0, 0.0]),
    ],
)
def test_an_integer_beyond_a_float_is_named(cli, tmp_path, field, value):
    gt, pred = files()
    pred["results"]["a"][0][field] = value
    message = refused(cli, tmp_path, gt, pred, "pred.json", f"results.a[0].{field}")
    assert message.startswith("expected a") and f"got {value!r}" in message


@pytest.mark.parametrize(
    ("key", "where"),
    [("translation", "ego_poses.a.translation"), ("rack", "bike_racks.a[0].translation")],
)
def test_an_integer_beyond_a_float_in_the_ground_truth_extras_is_named(cli, tmp_path, key, where):
    gt, pred = files()
    if key == "rack":
        gt["bike_racks"] = {"a": [{"translation": [HUGE, 0, 0], "size": [1, 1, 1]}]}
        gt["bike_racks"]["a"][0]["rotation"] = [1, 0, 0, 0]
    else:
        gt["ego_poses"]["a"] = {"translation": [HUGE, 0, 0], "rotation": [1, 0, 0, 0]}
    message = refused(cli, tmp_path, gt, pred, "gt.json", where)
    assert message.startswith(f"expected 3 finite numbers, got [{HUGE}, 0, 0]")


def test_a_large_integer_that_a_float_holds_is_read_as_that_float(cli, tmp_path):
    gt, pred = files()
    pred["results"]["a"][0]["detection_score"] = 10**30  # beyond 64 bits, not beyond a float
    code, out, _ = metrics(cli, tmp_path, gt, pred)
    assert code == 0 and json.loads(out)["mAP"] == pytest.approx(0.1)


def test_a_num_pts_beyond_64_bits_is_no_count(cli, tmp_path):
    gt, pred = files()
    gt["results"]["a"][0]["num_pts"] = 10**30
    message = refused(cli, tmp_path, gt, pred, "gt.json", "results.a[0].num_pts")
    assert message.startswith("must be a count of points") and message.endswith("got 1e+30")


@pytest.mark.parametrize(
    ("box_index", "field", "value"),
    [
        (0, "size", [True, 4.0, 1.5]),
        (0, "translation", [1.0, False, 1.0]),
        (0, "velocity", [0.0, True]),
        (1, "detection_score", True),  # next to a box with a float score
        (1, "num_pts", True),
    ],
)
def test_a_boolean_among_numbers_is_refused(cli, tmp_path, box_index, field, value):
    gt, pred = files()
    pred["results"]["a"].append(box(score=0.2))
    pred["results"]["a"][box_index][field] = value
    message = refused(cli, tmp_path, gt, pred, "pred.json", f"results.a[{box_index}].{field}")
    assert message.startswith("expected a") and message.endswith(f"got {value!r}")


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ('{"meta": {}, "results": {"a": [BOX], "a": [], "b": []}}', "results.a"),
        ('{"meta": {}, "results": {"b": []}, "results": {"a": [BOX], "b": []}}', "results"),
        ('{"meta": {}, "results": {"a": [BOX], "b": []}}', "results.a[0].detection_score"),
    ],
)
def test_a_repeated_key_is_named_not_silently_dropped(cli, tmp_path, text, key):
    one = json.dumps(box(score=0.5))
    if key.endswith("detection_score"):
        one = one.replace("0.5", '0.9, "detection_score": 0.5')
    message = refused(cli, tmp_path, files()[0], text.replace("BOX", one), "pred.json", key)
    assert message == "repeated in its object; give each key once (JSON readers keep only the last)"


def test_json_nested_too_deeply_is_named(cli, tmp_path):
    text = '{"meta": {}, "results": {"a": ' + "[" * 100_000 + "]" * 100_000 + "}}"
    message = refused(cli, tmp_path, files()[0], text, "pred.json", "")
    assert message == "invalid JSON: nested too deeply to read"


def test_an_integer_too_long_to_parse_is_named_with_its_place(cli, tmp_path):
    text = json.dumps(files()[1], indent=1).replace("0.5", "9" * 5000)  # the score
    line = text[: text.index("9" * 5000)].count("\n") + 1
    message = refused(cli, tmp_path, files()[0], text, "pred.json", "")
    assert message.startswith(f"invalid JSON at line {line} column ")
    assert message.endswith(": an integer of 5000 digits; at most 4300")


@pytest.mark.parametrize("name", ["gt.json/inside", "x" * 300])
def test_a_path_that_cannot_be_opened_is_named(cli, tmp_path, name):
    gt, pred = files()
    (tmp_path / "gt.json").write_text(json.dumps(gt))
    (tmp_path / "pred.json").write_text(json.dumps(pred))
    path = str(tmp_path / name)
    code, _, err = cli("metrics", "--gt", path, "--pred", str(tmp_path / "pred.json"))
    assert code == 2 and one_error_line(err).startswith(
        f"error: {path}: cannot read the ground-truth file ("
    )


def test_a_sample_token_with_a_line_break_stays_on_one_line(cli, tmp_path):
    gt, pred = files()
    pred["results"]["x\ny"] = []
    message = refused(cli, tmp_path, gt, pred, "pred.json", "results.x\\ny")
    assert message.startswith("sample not in the ground truth")


def test_a_null_sample_token_is_named_as_null_not_missing(cli, tmp_path):
    gt, pred = files()
    pred["results"]["a"][0]["sample_token"] = None
    message = refused(cli, tmp_path, gt, pred, "pred.json", "results.a[0].sample_token")
    assert message == "None does not match the sample it is listed under; give 'a'"


def test_a_zero_quaternion_as_ego_rotation_is_refused(cli, tmp_path):
    gt, pred = files()
    gt["ego_poses"]["b"] = {"translation": [0, 0, 0], "rotation": [0, 0, 0, 0]}
    message = refused(cli, tmp_path, gt, pred, "gt.json", "ego_poses.b.rotation")
    assert message == "must be a non-zero quaternion [w, x, y, z]"


@pytest.mark.parametrize("scale", [1e200, 1e-200])
def test_a_quaternion_of_any_scale_gives_its_heading(cli, tmp_path, scale):
    gt, pred = files()
    gt["results"]["a"][0] = box(yaw=math.pi / 2, num_pts=3)
    pred["results"]["a"][0]["rotation"] = [scale, 0.0, 0.0, scale]  # a quarter turn
    code, out, err = metrics(cli, tmp_path, gt, pred)
    assert code == 0 and err == ""
    assert json.loads(out)["label_tp_errors"]["car"]["orient_err"] == pytest.approx(0.0, abs=1e-9)


def test_a_ground_truth_without_samples_is_refused(cli, tmp_path):
    empty = {"meta": {}, "results": {}}
    message = refused(cli, tmp_path, empty, empty, "gt.json", "results")
    assert message.startswith("no samples; the ground truth lists every sample of its split")


# --- grid shard outputs ---------------------------------------------------------------------


def record(row: str, grid: str = "g", **extra: Any) -> dict:
    """A run record as `sparsekit grid` writes it, less the fields the tables do not read."""
    return {
        "run": f"{row}-s0",
        "row": row,
        "row_index": 0,
        "seed": 0,
        "grid": grid,
        "strategy": {"name": "dense", "tkr": 1.0},
        "metrics": {"NDS": 0.4, "mAP": 0.3},
        "bench": None,
        "config_sha": "abc",
        "finished_at": "2026-01-01T00:00:00+00:00",
    } | extra


def merge(cli, tmp_path: Path, *shards: list[dict] | str) -> tuple[int, str, Path]:
    folders = []
    for i, content in enumerate(shards):
        folder = tmp_path / f"s{i}"
        folder.mkdir()
        if not isinstance(content, str):
            content = "".join(json.dumps(r) + "\n" for r in content)
        (folder / "results.jsonl").write_text(content)
        folders.append(str(folder))
    out = tmp_path / "merged"
    code, _, err = cli("grid", "--merge", *folders, "--out", str(out))
    return code, err, out


def test_merging_shards_of_different_grids_is_refused_before_writing(cli, tmp_path):
    code, err, out = merge(cli, tmp_path, [record("dense")], [record("random", grid="other")])
    assert code == 2 and one_error_line(err) == (
        f"error: {tmp_path / 's1'}: random-s0: run 'random-s0' is of grid 'other', run "
        f"'dense-s0' of {tmp_path / 's0'} of grid 'g'; merge the shards of one grid"
    )
    assert not out.exists()


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"metrics": {"NDS": True, "mAP": 0.3}}, "metrics.NDS is True; a run record has a number"),
        ({"metrics": {"NDS": "0.4"}}, "metrics.NDS is '0.4'; a run record has a number"),
        ({"metrics": {"mAP": [0.3]}}, "metrics.mAP is [0.3]; a run record has a number"),
        ({"grid": 7}, "grid is 7; a run record has a string there"),
    ],
)
def test_a_record_field_of_the_wrong_type_is_named(cli, tmp_path, change, message):
    code, err, out = merge(cli, tmp_path, [record("dense") | change])
    line = one_error_line(err)
    assert code == 2 and line.startswith(f"error: {tmp_path / 's0' / 'results.jsonl'}: line 1: ")
    assert message in line and not out.exists()


@pytest.mark.parametrize(
    "line",
    ['{"run": ' + "[" * 100_000 + "]" * 100_000 + "}", '{"run": "a", "seed": ' + "9" * 5000 + "}"],
)
def test_a_results_line_json_cannot_parse_is_named(cli, tmp_path, line):
    code, err, out = merge(cli, tmp_path, json.dumps(record("dense")) + "\n" + line + "\n")
    assert code == 2 and one_error_line(err) == (
        f"error: {tmp_path / 's0' / 'results.jsonl'}: line 2 is not JSON; remove it "
        "(results.jsonl holds one JSON object per line)"
    )
    assert not out.exists()


# --- checkpoints ----------------------------------------------------------------------------


def micro_state() -> dict:
    import torch

    from sparsekit.recipe import load_recipe
    from sparsekit.train.build import build_detector

    torch.manual_seed(0)
    return build_detector(load_recipe(MICRO)).state_dict()


def spoilt(state: dict, name: str) -> dict:
    """The state dict with its first floating tensor (`anchors`) spoilt as `name` says."""
    import torch

    state = dict(state)
    if name == "int-key":
        return state | {3: torch.zeros(1)}
    value = state["anchors"]
    state["anchors"] = {
        "nan": torch.full_like(value, math.nan),
        "inf": value.clone().index_fill_(0, torch.tensor([1]), math.inf),
        "int": value.to(torch.int64),
        "bool": value.bool(),
        "complex": value.to(torch.complex64),
        "sparse": value.to_sparse(),
    }[name]
    return state


SPOILT = {
    "int-key": "model: holds a key 3 of type int, not a parameter name",
    "nan": "anchors: holds NaN or infinite values (weights of a diverged run?)",
    "inf": "anchors: holds NaN or infinite values (weights of a diverged run?)",
    "int": "anchors: checkpoint dtype torch.int64 (integer) differs from the model's "
    "torch.float32 (floating)",
    "bool": "anchors: checkpoint dtype torch.bool (bool) differs from the model's torch.float32",
    "complex": "anchors: checkpoint dtype torch.complex64 (complex) differs",
    "sparse": "anchors: holds a torch.sparse_coo tensor, not a dense one",
}


@pytest.fixture(scope="module")
def micro_weights() -> dict:
    return micro_state()


@pytest.mark.parametrize("name", list(SPOILT))
@pytest.mark.parametrize("command", ["eval", "viz"])
def test_a_spoilt_state_dict_is_named_with_its_tensor(cli, tmp_path, micro_weights, name, command):
    import torch

    from sparsekit.recipe import load_recipe

    run = tmp_path / "run"
    run.mkdir()
    ckpt = run / "final.pt"
    torch.save(spoilt(micro_weights, name), ckpt)
    out = tmp_path / "out"
    if command == "eval":
        args = ["eval", str(MICRO), "--checkpoint", str(ckpt), "--out", str(out)]
    else:
        load_recipe(MICRO).write(run / "recipe.toml")
        args = ["viz", str(run), "--sample", "0", "--out", str(out)]
    code, _, err = cli(*args)
    line = one_error_line(err)
    assert code == 2 and line.startswith(f"error: {ckpt}: {SPOILT[name]}"), line
    assert not out.exists()


def test_a_pickle_that_weights_only_refuses_is_one_line(cli_process, tmp_path):
    ckpt = tmp_path / "c.pt"
    ckpt.write_bytes(pickle.dumps({"model": {1, 2}}, protocol=4))  # torch warns of protocol 4
    out = tmp_path / "out"
    done = cli_process("eval", str(MICRO), "--checkpoint", str(ckpt), "--out", str(out))
    assert done.returncode == 2 and one_error_line(done.stderr).startswith(
        f"error: {ckpt}: cannot read checkpoint (UnpicklingError)"
    )
    assert not out.exists()


def test_torch_s_warnings_of_a_checkpoint_that_loads_are_kept(tmp_path, monkeypatch):
    import warnings

    import torch

    from sparsekit.train.build import read_checkpoint

    def load(*args, **kwargs):
        warnings.warn("a warning of torch.load", UserWarning, stacklevel=1)
        return {"anchors": torch.zeros(1)}

    ckpt = tmp_path / "c.pt"
    ckpt.write_bytes(b"read by the stand-in")
    monkeypatch.setattr(torch, "load", load)
    with pytest.warns(UserWarning, match="a warning of torch.load"):
        assert set(read_checkpoint(ckpt)["model"]) == {"anchors"}
