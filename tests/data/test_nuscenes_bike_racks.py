"""Bicycle racks from a nuScenes dataset reach the ground-truth file, so that the evaluation
leaves out the cycles parked in them as the devkit does.

Devkit rule (`eval/common/loaders.py` filter_eval_boxes): for every sample, the annotations of
category `static_object.bicycle_rack` are boxes (translation, size, rotation as the table has
them); a bicycle or motorcycle whose centre lies inside one of its sample's racks is not
evaluated, neither as ground truth nor as a prediction. Before, the reader skipped the racks
with every category that is not a detection class, and a parked bicycle counted as a miss.
"""

from __future__ import annotations

import json
import shutil
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from sparsekit.data.ground_truth import write_ground_truth
from sparsekit.data.nuscenes_reader import read_nuscenes
from sparsekit.eval.detection import evaluate
from sparsekit.eval.filters import SkippedBoxesWarning

VERSION = "v1.0-mini"
THRESHOLDS = ("0.5", "1.0", "2.0", "4.0")
RACK_SIZE = [2.0, 3.0, 1.5]  # [w, l, h], about the cycle's centre: it lies well inside
RACK_ROTATION = [0.9238795325112867, 0.0, 0.0, 0.3826834323650898]  # 45 degrees about z


def table(root: Path, name: str) -> list[dict[str, Any]]:
    return json.loads((root / VERSION / f"{name}.json").read_text())


def write_table(root: Path, name: str, rows: list[dict[str, Any]]) -> None:
    (root / VERSION / f"{name}.json").write_text(json.dumps(rows))


def category_of(root: Path) -> dict[str, str]:
    """Annotation token -> category name, through the instance (the devkit's reverse index)."""
    names = {c["token"]: c["name"] for c in table(root, "category")}
    of_instance = {i["token"]: names[i["category_token"]] for i in table(root, "instance")}
    return {a["token"]: of_instance[a["instance_token"]] for a in table(root, "sample_annotation")}


def add_rack(root: Path, ann: dict[str, Any]) -> dict[str, Any]:
    """A rack instance with one annotation centred on `ann` (a cycle's), in its sample."""
    rack_category = next(
        c["token"] for c in table(root, "category") if c["name"] == "static_object.bicycle_rack"
    )
    instances = table(root, "instance")
    instances.append(
        {
            "token": "rack-instance",
            "category_token": rack_category,
            "nbr_annotations": 1,
            "first_annotation_token": "rack-ann",
            "last_annotation_token": "rack-ann",
        }
    )
    write_table(root, "instance", instances)
    rack = {
        "token": "rack-ann",
        "sample_token": ann["sample_token"],
        "instance_token": "rack-instance",
        "visibility_token": "4",
        "attribute_tokens": [],
        "translation": list(ann["translation"]),
        "size": RACK_SIZE,
        "rotation": RACK_ROTATION,
        "num_lidar_pts": 10,
        "num_radar_pts": 0,
        "prev": "",
        "next": "",
    }
    anns = table(root, "sample_annotation")
    anns.append(rack)
    write_table(root, "sample_annotation", anns)
    return rack


@pytest.fixture
def racked(exported: Path, tmp_path: Path) -> tuple[Path, dict[str, Any], dict[str, Any]]:
    """A copy of the export with a rack around one seen bicycle (or motorcycle)."""
    root = tmp_path / "nusc"
    shutil.copytree(exported, root)
    category = category_of(root)
    cycle = next(
        a
        for a in table(root, "sample_annotation")
        if category[a["token"]] in ("vehicle.bicycle", "vehicle.motorcycle")
        and a["num_lidar_pts"] > 0
    )
    return root, cycle, add_rack(root, cycle)


def test_the_reader_keeps_each_samples_racks_as_the_table_has_them(racked):
    root, cycle, rack = racked
    scenes = read_nuscenes(root, VERSION)
    found = [
        (token, racks)
        for scene in scenes
        for token, racks in zip(scene.sample_tokens, scene.bike_racks, strict=True)
        if racks
    ]
    want = {k: rack[k] for k in ("translation", "size", "rotation")}
    assert found == [(cycle["sample_token"], [want])]


def test_a_cycle_in_a_rack_is_left_out_of_the_evaluation(racked, tmp_path):
    """A submission of every ground-truth box but the racked cycle: a perfect score for its
    class once the rack is in the ground-truth file (before, a miss: AP below 1)."""
    root, cycle, rack = racked
    gt_path = write_ground_truth(read_nuscenes(root, VERSION), tmp_path / "gt.json")
    gt = json.loads(gt_path.read_text())
    want = {k: rack[k] for k in ("translation", "size", "rotation")}
    assert gt["bike_racks"] == {cycle["sample_token"]: [want]}
    # The racked cycle is the box of its sample whose global centre is the annotation's.
    boxes = gt["results"][cycle["sample_token"]]
    centres = np.array([b["translation"] for b in boxes])
    racked_box = int(np.argmin(np.linalg.norm(centres - cycle["translation"], axis=1)))
    assert np.allclose(centres[racked_box], cycle["translation"], atol=1e-4)
    name = boxes[racked_box]["detection_name"]
    keys = ("sample_token", "translation", "size", "rotation", "velocity", "detection_name")
    pred = {
        "meta": {"use_camera": True},
        "results": {
            token: [
                {k: b[k] for k in keys}
                | {"detection_score": 0.9, "attribute_name": b["attribute_name"]}
                for i, b in enumerate(sample)
                if not (token == cycle["sample_token"] and i == racked_box)
            ]
            for token, sample in gt["results"].items()
        },
    }
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SkippedBoxesWarning)
        with_rack = evaluate(gt, pred)
        del gt["bike_racks"]
        without = evaluate(gt, pred)
    # (The devkit's 101-point AP of a perfect class is 1 to within its float rounding.)
    assert with_rack["label_aps"][name] == pytest.approx(dict.fromkeys(THRESHOLDS, 1.0), abs=1e-12)
    assert all(ap < 1.0 for ap in without["label_aps"][name].values())


def test_a_synthetic_world_has_no_racks_and_writes_none(tiny_train, tmp_path):
    """Where the source has no racks, the file has no `bike_racks` (the filter is not applied),
    rather than an empty table that says every sample was checked."""
    assert all(scene.bike_racks is None for scene in tiny_train)
    gt = json.loads(write_ground_truth(tiny_train, tmp_path / "gt.json").read_text())
    assert "bike_racks" not in gt
