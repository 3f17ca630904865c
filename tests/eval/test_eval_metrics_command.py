"""`sparsekit metrics` prints the devkit's summary, or one JSON object with `--json`."""

from __future__ import annotations

import json

from eval_builders import box


def files(write_json):
    pose = {"translation": [0.0, 0.0, 0.0], "rotation": [1.0, 0.0, 0.0, 0.0]}
    gt = {
        "meta": {},
        "ego_poses": {"a": pose},
        "results": {"a": [box("a", 1, 0, "barrier", num_pts=2), box("a", 9, 0, num_pts=0)]},
    }
    pred = {"meta": {}, "results": {"a": [box("a", 1, 0, "barrier", score=0.5)]}}
    return write_json("gt.json", gt), write_json("pred.json", pred)


def test_json_output_has_the_summary_and_per_class_metrics(cli, write_json):
    gt, pred = files(write_json)
    code, out, err = cli("metrics", "--gt", gt, "--pred", pred, "--json")
    assert code == 0
    metrics = json.loads(out)
    assert {"mAP", "NDS", "mATE", "mASE", "mAOE", "mAVE", "mAAE"} <= set(metrics)
    assert metrics["label_aps"]["barrier"]["0.5"] == 1.0000000000000004
    assert metrics["label_tp_errors"]["barrier"]["vel_err"] is None
    assert err.strip() == (
        f"warning: {gt}: 1 of 2 ground-truth boxes not evaluated, as the "
        "official evaluation does: 0 beyond their class range, 1 with "
        "num_pts == 0, 0 cycles in a bike rack"
    )


def test_text_output_lists_every_class(cli, write_json):
    gt, pred = files(write_json)
    code, out, _ = cli("metrics", "--gt", gt, "--pred", pred)
    assert code == 0 and out.startswith("mAP: 0.1000\nmATE:")
    assert "barrier" in out and "traffic_cone" in out and "NDS:" in out


def test_nuscenes_r_adds_the_relevance_metrics(cli, write_json):
    pose = {"translation": [0.0, 0.0, 0.0], "rotation": [1.0, 0.0, 0.0, 0.0]}
    gt = {
        "meta": {},
        "ego_poses": {"a": pose},
        "results": {"a": [box("a", 1, 0, relevant=True), box("a", 25, 0, relevant=False)]},
    }
    pred = {"meta": {}, "results": {"a": [box("a", 1, 0, score=0.5)]}}
    args = ("metrics", "--gt", write_json("gt.json", gt), "--pred", write_json("p.json", pred))
    code, out, _ = cli(*args, "--nuscenes-r", "--json")
    metrics = json.loads(out)
    assert code == 0 and metrics["mAP_RM"] == metrics["mAP_RA"] == 0.10000000000000005
    assert metrics["mAP"] < 0.1
    code, out, _ = cli(*args, "--nuscenes-r", "--ra-radius", "30")
    assert code == 0 and "mAP_RA: 0.0444" in out and "NDS_RM:" in out
