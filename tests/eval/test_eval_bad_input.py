"""Bad box files are user errors naming the file and the box, never tracebacks."""

from __future__ import annotations

import math
import warnings

import pytest
from eval_builders import box, files

from sparsekit.errors import UserError
from sparsekit.eval.detection import evaluate
from sparsekit.eval.filters import SkippedBoxesWarning


def good():
    gt = {"meta": {}, "results": {"a": [box("a", 1, 0, num_pts=3)], "b": []}}
    pred = {"meta": {}, "results": {"a": [box("a", 1, 0, score=0.5)], "b": []}}
    return gt, pred


def error_of(gt, pred, write_json) -> UserError:
    with pytest.raises(UserError) as err:
        evaluate(write_json("gt.json", gt), write_json("pred.json", pred))
    return err.value


def test_a_missing_file_is_named(tmp_path):
    with pytest.raises(UserError, match="no such ground-truth file") as err:
        evaluate(tmp_path / "nope.json", tmp_path / "pred.json")
    assert err.value.file == str(tmp_path / "nope.json")


def test_invalid_json_names_the_line(tmp_path, write_json):
    (tmp_path / "pred.json").write_text('{"results": {\n  "a": [,]}}')
    with pytest.raises(UserError, match="invalid JSON at line 2") as err:
        evaluate(write_json("gt.json", good()[0]), tmp_path / "pred.json")
    assert err.value.file.endswith("pred.json")
    # ... and says what the file should hold.
    layout = '{"meta": {...}, "results": {sample_token: [box, ...]}}'
    assert err.value.message.endswith(f"; give the prediction file as JSON, {layout}")


def test_json_that_is_not_an_object_says_what_the_file_should_hold(tmp_path, write_json):
    with pytest.raises(UserError) as err:
        evaluate(write_json("gt.json", good()[0]), write_json("pred.json", [1]))
    assert err.value.message == (
        'expected a JSON object, got list; give {"meta": {...}, "results": {sample_token: '
        "[box, ...]}}"
    )


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("size", [1.0, math.nan, 1.0], "must be 3 positive finite numbers"),
        ("size", [1.0, 0.0, 1.0], "must be 3 positive finite numbers"),
        ("size", [1.0, -2.0, 1.0], "must be 3 positive finite numbers"),
        ("size", [1.0, 2.0], "expected a list of 3 numbers"),
        ("size", [2.0, 4.0, 1e308], "must have a volume w * l * h that a float holds"),
        ("size", [1e-200, 1e-200, 1.0], "must have a volume w * l * h that a float holds"),
        ("translation", [1.0, math.inf, 0.0], "must be 3 finite numbers"),
        ("rotation", [0.0, 0.0, 0.0, 0.0], "non-zero quaternion"),
        ("detection_score", math.nan, "must be a finite number"),
        ("detection_score", "high", "expected a number"),
        ("detection_name", "tank", "unknown value 'tank'; valid: car, truck"),
        ("attribute_name", "vehicle.flying", "unknown value 'vehicle.flying'"),
        ("sample_token", "b", "'b' does not match the sample"),
    ],
)
def test_a_bad_prediction_box_names_file_sample_box_and_field(write_json, field, value, message):
    gt, pred = good()
    pred["results"]["a"][0][field] = value
    err = error_of(gt, pred, write_json)
    assert err.file.endswith("pred.json") and err.key == f"results.a[0].{field}"
    assert message in err.message


def test_a_missing_field_is_named(write_json):
    gt, pred = good()
    del gt["results"]["a"][0]["velocity"]
    err = error_of(gt, pred, write_json)
    assert err.file.endswith("gt.json") and err.key == "results.a[0].velocity"
    assert err.message == "missing"


def test_a_prediction_for_an_unknown_sample_is_named(write_json):
    gt, pred = good()
    pred["results"]["zzz"] = [box("zzz", 0, 0, score=0.1)]
    err = error_of(gt, pred, write_json)
    assert err.key == "results.zzz" and "sample not in the ground truth" in err.message


def test_a_submission_missing_samples_is_an_error(write_json):
    gt, pred = good()
    del pred["results"]["b"]
    err = error_of(gt, pred, write_json)
    assert err.key == "results" and "1 ground-truth samples have no entry, e.g. 'b'" in err.message


def test_a_submission_needs_meta_and_results(write_json):
    gt, pred = good()
    del pred["meta"]
    assert error_of(gt, pred, write_json).key == "meta"
    assert error_of(gt, {"meta": {}}, write_json).key == "results"


def test_nan_velocity_is_allowed_as_in_the_nuscenes_database():
    gt, pred = good()
    gt["results"]["a"][0]["velocity"] = [math.nan, math.nan]
    with pytest.warns(UserWarning, match="class ranges not applied"):
        m = evaluate(gt, pred)
    assert m["label_tp_errors"]["car"]["vel_err"] == 1.0  # all-NaN errors count as 1


def test_a_relevant_flag_must_be_a_bool(write_json):
    gt, pred = good()
    gt["results"]["a"][0]["relevant"] = "yes"
    assert "expected true or false" in error_of(gt, pred, write_json).message


def test_ego_poses_must_cover_every_sample(write_json):
    gt, pred = good()
    gt["ego_poses"] = {"a": {"translation": [0, 0, 0], "rotation": [1, 0, 0, 0]}}
    err = error_of(gt, pred, write_json)
    assert err.key == "ego_poses.b" and "every sample needs an ego pose" in err.message


def test_cli_prints_one_error_line_and_exits_2(cli, tmp_path, write_json):
    gt, pred = good()
    pred["results"]["a"][0]["size"] = [1.0, -1.0, 1.0]
    pred_path = write_json("pred.json", pred)
    code, out, err = cli("metrics", "--gt", write_json("gt.json", gt), "--pred", pred_path)
    assert code == 2 and out == ""
    assert err.strip() == (
        f"error: {pred_path}: results.a[0].size: must be 3 positive finite "
        "numbers [w, l, h], got [1.0, -1.0, 1.0]"
    )


@pytest.mark.parametrize("value", [["1", 2.0, 3.0], [None, 2.0, 3.0], [[1.0], 2.0, 3.0]])
def test_a_non_number_in_a_vector_is_named(write_json, value):
    gt, pred = good()
    pred["results"]["a"][0]["translation"] = value
    err = error_of(gt, pred, write_json)
    assert err.key == "results.a[0].translation" and "expected a list of 3 numbers" in err.message


def test_lengths_beyond_a_float_are_inf_as_the_devkits_without_warnings(write_json):
    # A prediction 1e308 m away is beyond every class range and one with a speed of 1e308 m/s
    # has an infinite velocity error (np.linalg.norm overflows to inf in the devkit as well):
    # no overflow warning on the way.
    gt, pred = files(
        [box("s0", 1, 0), box("s0", 9, 0)],
        [box("s0", 1e308, 0, score=0.9), box("s0", 1, 0, score=0.8, velocity=(1e308, 0))],
    )
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        with pytest.warns(SkippedBoxesWarning, match="1 of 2 predicted boxes not evaluated"):
            m = evaluate(write_json("gt.json", gt), write_json("pred.json", pred))
    assert m["label_tp_errors"]["car"]["vel_err"] == math.inf and m["mAVE"] == math.inf
    assert m["label_tp_errors"]["car"]["trans_err"] == 0.0
