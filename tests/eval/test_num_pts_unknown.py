"""`num_pts: -1` is "unknown", as in the nuScenes devkit.

nuscenes-devkit, `eval/detection/data_classes.py` DetectionBox: the constructor's default is
`num_pts=-1` ("Nbr. LIDAR or RADAR inside the box. Only for gt boxes."), `serialize` writes
`'num_pts': self.num_pts` for every box, so a prediction file dumped by the devkit carries
`"num_pts": -1` on each box, and `deserialize` reads a missing value as -1
(`num_pts=-1 if 'num_pts' not in content else int(content['num_pts'])`).
`eval/common/loaders.py` filter_eval_boxes, applied to the ground truth and to the predictions
alike, then drops only `box.num_pts == 0` ("Eval boxes have -1 points by default"): a box with
-1 is kept and evaluated exactly as one without `num_pts`. Other negative or fractional values
are no count of points and stay rejected.
"""

from __future__ import annotations

import copy
import json
import warnings

import pytest
from eval_builders import box, files, random_files

from sparsekit.errors import UserError
from sparsekit.eval.boxfile import load_box_file
from sparsekit.eval.detection import evaluate


def devkit_dump(pred: dict) -> dict:
    """The submission as the devkit's DetectionBox.serialize writes it: num_pts -1 on each box."""
    out = copy.deepcopy(pred)
    for boxes in out["results"].values():
        for b in boxes:
            b["num_pts"] = -1
    return out


def evaluate_files(gt: dict, pred: dict, write_json) -> tuple[str, list[str]]:
    """The metrics (as exact JSON text, NaN included) and the warnings of one evaluation, the
    files written to the same paths so that the warnings' file names agree."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        m = evaluate(write_json("gt.json", gt), write_json("pred.json", pred))
    return json.dumps(m, sort_keys=True), [str(w.message) for w in caught]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_devkit_dumped_prediction_file_evaluates_as_the_same_file_without_num_pts(
    seed, write_json
):
    gt, pred = random_files(seed)
    dumped = devkit_dump(pred)
    assert all(b["num_pts"] == -1 for boxes in dumped["results"].values() for b in boxes)
    plain, plain_warnings = evaluate_files(gt, pred, write_json)
    unknown, unknown_warnings = evaluate_files(gt, dumped, write_json)
    assert unknown == plain
    assert unknown_warnings == plain_warnings
    # No prediction is dropped for its -1.
    for w in unknown_warnings:
        assert "predicted boxes" not in w or ", 0 with num_pts == 0," in w
    assert json.loads(unknown)["num_pred"] > 0


def test_num_pts_minus_one_loads_as_unknown_like_a_missing_value(write_json):
    # -1 given as an int or as a float (the devkit takes int(-1.0) == -1), or left out.
    pred = {
        "meta": {},
        "results": {
            "a": [
                box("a", 0, 0, score=0.5, num_pts=-1),
                box("a", 1, 0, score=0.5, num_pts=-1.0),
                box("a", 2, 0, score=0.5),
                box("a", 3, 0, score=0.5, num_pts=0),
                box("a", 4, 0, score=0.5, num_pts=7),
            ]
        },
    }
    table = load_box_file(write_json("pred.json", pred), predictions=True).boxes
    assert table.num_pts.tolist() == [-1, -1, -1, 0, 7]
    assert table.num_pts.dtype.kind == "i"


def test_metrics_command_accepts_a_devkit_dumped_prediction_file(cli, write_json):
    gt, pred = random_files(3)
    gt_path = write_json("gt.json", gt)
    code, plain, _ = cli("metrics", "--gt", gt_path, "--pred", write_json("p.json", pred), "--json")
    assert code == 0
    dumped_path = write_json("dumped.json", devkit_dump(pred))
    code, out, _ = cli("metrics", "--gt", gt_path, "--pred", dumped_path, "--json")
    assert code == 0 and out == plain


def test_a_ground_truth_box_with_num_pts_minus_one_is_evaluated_as_one_without_num_pts(
    tmp_path, write_json
):
    """Rule (devkit filter_eval_boxes: keep `not box.num_pts == 0`): a ground-truth box with
    num_pts -1 is not dropped; it counts in num_gt and is matched exactly as the same box with
    no num_pts (or with any positive count); only num_pts == 0 is left out."""
    gts = [
        box("s0", 0, 0, num_pts=-1),
        box("s0", 10, 0, num_pts=0),
        box("s0", 20, 0, num_pts=4),
        box("s0", 30, 0, "pedestrian", size=(0.6, 0.6, 1.8), num_pts=-1),
    ]
    preds = [
        box("s0", 0.2, 0, score=0.9),
        box("s0", 10, 0, score=0.8),
        box("s0", 20, 0, score=0.7),
        box("s0", 30, 0.1, "pedestrian", size=(0.6, 0.6, 1.8), score=0.6),
    ]
    unknown, unknown_warnings = evaluate_files(*files(gts, preds), write_json)
    m = json.loads(unknown)
    assert m["num_gt"] == 3 and m["num_pred"] == 4
    assert unknown_warnings == [
        f"{tmp_path / 'gt.json'}: 1 of 4 ground-truth boxes not evaluated, as the official "
        "evaluation does: 0 beyond their class range, 1 with num_pts == 0, 0 cycles in a bike rack"
    ]
    # The pedestrian at -1 is found: an AP of 1 at every threshold is only reached if it counts.
    assert set(m["label_aps"]["pedestrian"].values()) == {1.0000000000000004}

    missing = [{k: v for k, v in b.items() if not (k == "num_pts" and v == -1)} for b in gts]
    assert evaluate_files(*files(missing, preds), write_json) == (unknown, unknown_warnings)
    counted = [b | {"num_pts": 9} if b["num_pts"] == -1 else b for b in gts]
    assert evaluate_files(*files(counted, preds), write_json) == (unknown, unknown_warnings)


@pytest.mark.parametrize(("value", "shown"), [(-2, "-2.0"), (1.5, "1.5"), (-1.5, "-1.5")])
@pytest.mark.parametrize("which", ["gt", "pred"])
def test_other_negative_or_fractional_num_pts_are_still_rejected(
    tmp_path, write_json, which, value, shown
):
    # The second box of sample b is bad; the first, at -1, is not.
    score = 0.5 if which == "pred" else None
    gt = {"meta": {}, "results": {"a": [box("a", 1, 0, num_pts=3)], "b": []}}
    pred = {"meta": {}, "results": {"a": [box("a", 1, 0, score=0.5)], "b": []}}
    (gt if which == "gt" else pred)["results"]["b"] = [
        box("b", 0, 0, score=score, num_pts=-1),
        box("b", 1, 0, score=score, num_pts=value),
    ]
    with pytest.raises(UserError) as err:
        evaluate(write_json("gt.json", gt), write_json("pred.json", pred))
    assert err.value.file == str(tmp_path / f"{which}.json")
    assert err.value.key == "results.b[1].num_pts"
    assert err.value.message == (
        f"must be a count of points (an integer >= 0) or -1 for unknown, got {shown}"
    )


def test_the_cli_names_a_bad_num_pts_on_one_line(cli, write_json):
    gt = {"meta": {}, "results": {"a": [box("a", 1, 0, num_pts=-2)]}}
    pred = {"meta": {}, "results": {"a": [box("a", 1, 0, score=0.5, num_pts=-1)]}}
    gt_path = write_json("gt.json", gt)
    code, out, err = cli("metrics", "--gt", gt_path, "--pred", write_json("pred.json", pred))
    assert code == 2 and out == ""
    assert err.strip() == (
        f"error: {gt_path}: results.a[0].num_pts: must be a count of points "
        "(an integer >= 0) or -1 for unknown, got -2.0"
    )
