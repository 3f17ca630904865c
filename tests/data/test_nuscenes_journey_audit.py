"""A researcher's journey through an exported nuScenes dataset, and its on-disk reader audited:
the export reads back as the synthetic world it came from (futures, so relevance labels,
included), and malformed records or images are one error naming the file, record and field
when the dataset is read, never read silently wrong."""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from malformed import TINY, one_error_line
from test_data_nuscenes import copy_of, edit_table
from test_nuscenes_reader_malformed import refused

from sparsekit.data.config import DataConfig
from sparsekit.data.nuscenes_reader import nuscenes_split, read_nuscenes
from sparsekit.data.poses import wrap_angle
from sparsekit.errors import UserError
from sparsekit.eval.relevance import sample_relevance


def matched(a, b, f: int) -> list[int]:
    """For each box of frame f of scene a, the index of the same box in scene b."""
    return [int(np.argmin(np.abs(b.boxes[f][:, :2] - box[:2]).sum(axis=1))) for box in a.boxes[f]]


# --- the journey: the export is the world -------------------------------------------------


def test_an_export_reads_back_the_world_s_futures_and_relevance(exported, tiny_train, tmp_path):
    """Before, the futures stopped at the scene's last keyframe and wherever an agent left the
    annotated range (the world simulates both): `eval` of the shipped checkpoint on the export
    scored NDS_RM 0.1192 against the synthetic recipe's 0.1197 (325 relevant boxes, not 395)."""
    back = read_nuscenes(exported, "v1.0-mini")
    relevant = 0
    for a, b in zip(tiny_train, back, strict=True):
        np.testing.assert_allclose(b.ego_future, a.ego_future, atol=1e-4)
        for f in range(len(a)):
            j = matched(a, b, f)
            got, want = b.future[f][j], a.future[f]
            assert np.isnan(got).sum() == np.isnan(want).sum()
            np.testing.assert_allclose(got[..., :2], want[..., :2], atol=1e-4)
            np.testing.assert_allclose(wrap_angle(got[..., 2] - want[..., 2]), 0.0, atol=1e-5)
            labels = sample_relevance(a.boxes[f], a.future[f], a.ego_future[f])
            assert (sample_relevance(b.boxes[f], b.future[f], b.ego_future[f])[j] == labels).all()
            relevant += int(labels.sum())
    assert relevant > 0
    # A real nuScenes dataset has neither field: its futures stop where its keyframes do.
    root = copy_of(exported, tmp_path)
    edit_table(root, "sample", lambda rows: [r.pop("ego_future", None) for r in rows])
    edit_table(root, "sample_annotation", lambda rows: [r.pop("future", None) for r in rows])
    scene = read_nuscenes(root, "v1.0-mini")[0]
    n = len(scene)
    assert np.isnan(scene.ego_future[0, n:]).all() and not np.isnan(scene.ego_future[0, :n]).any()


def test_a_version_folder_the_recipe_does_not_name_says_which_one_is_there(exported):
    """Before: only 'set data.nuscenes_root to the folder that holds samples/ and
    v1.0-trainval/*.json', though the root was right and held v1.0-mini."""
    cfg = DataConfig(
        source="nuscenes", nuscenes_root=str(exported), nuscenes_version="v1.0-trainval"
    )
    with pytest.raises(UserError) as err:
        nuscenes_split(cfg, "val")
    assert err.value.file == str(exported / "v1.0-trainval")
    assert (
        f"{exported} holds the tables of 'v1.0-mini', not of 'v1.0-trainval': set "
        "data.nuscenes_version = 'v1.0-mini' to read them" in err.value.message
    )


@pytest.mark.parametrize("version", ["/etc", "..", "v1.0-mini/x", ""])
def test_the_reader_refuses_a_version_that_is_not_one_folder_name(exported, version):
    """Recipes refused these already; a caller of the reader itself had read `/etc` as the
    table folder (a path joined onto the root replaces it)."""
    with pytest.raises(UserError) as err:
        read_nuscenes(exported, version)
    assert err.value.file == str(exported) and err.value.key == "data.nuscenes_version"
    assert f"{version!r} is not a table folder name" in err.value.message


def test_a_relative_root_that_is_not_there_says_where_it_was_looked_for(tmp_path, monkeypatch):
    """A relative nuscenes_root is read from the working directory (base and init are relative
    to the recipe): before, the error did not say so."""
    monkeypatch.chdir(tmp_path)
    cfg = DataConfig(source="nuscenes", nuscenes_root="nusc")
    with pytest.raises(UserError) as err:
        nuscenes_split(cfg, "val")
    assert err.value.message.endswith(
        f"a relative data.nuscenes_root is taken from the working directory ({tmp_path}), not "
        "from the recipe's folder"
    )


# --- malformed tables ------------------------------------------------------------------------


def first(field: str, value: Any):
    def change(rows: list[dict[str, Any]]) -> None:
        rows[0][field] = value

    return change


def without_velocity(change):
    """Drop the export's velocities (as real nuScenes has none: velocity then comes from the
    prev/next neighbours), then apply `change`."""

    def edit(rows: list[dict[str, Any]]) -> None:
        for r in rows:
            r.pop("velocity")
        change(rows)

    return edit


def next_is_another_instance(rows: list[dict[str, Any]]) -> None:
    by = {r["token"]: r for r in rows}
    ann = next(r for r in rows if r["next"])
    later = by[ann["next"]]["sample_token"]
    other = next(
        r
        for r in rows
        if r["sample_token"] == later and r["instance_token"] != ann["instance_token"]
    )
    ann["next"] = other["token"]


def loop_to_itself(rows: list[dict[str, Any]]) -> None:
    rows[0]["prev"] = rows[0]["token"]


def two_cycle(rows: list[dict[str, Any]]) -> None:
    by = {r["token"]: r for r in rows}
    ann = next(r for r in rows if r["next"] and not r["prev"])
    by[ann["next"]]["next"], ann["prev"] = ann["token"], ann["next"]


@pytest.mark.parametrize(
    ("table", "change", "key", "message"),
    [
        # Before, read as visibility level 9, and 'x' as 0 (unknown).
        (
            "sample_annotation",
            first("visibility_token", "9"),
            ".visibility_token",
            "got '9'; expected a string: a visibility level's token, '1', '2', '3', '4', or ''",
        ),
        ("sample_annotation", first("visibility_token", "x"), ".visibility_token", "got 'x'"),
        # Before, the velocity was derived from another object's centre, or silently NaN.
        (
            "sample_annotation",
            without_velocity(next_is_another_instance),
            ".next",
            "an annotation of instance ",
        ),
        ("sample_annotation", without_velocity(loop_to_itself), ".prev", "not before this"),
        ("sample_annotation", without_velocity(two_cycle), ".prev", "not before this"),
        # Before, the first known attribute was kept and the rest dropped.
        (
            "sample_annotation",
            lambda rows: next(r for r in rows if r["attribute_tokens"]).update(
                attribute_tokens=next(r for r in rows if r["attribute_tokens"])["attribute_tokens"]
                * 2
            ),
            ".attribute_tokens",
            "got 2 attribute tokens",
        ),
        # Before, read as no attribute.
        (
            "attribute",
            lambda rows: [r.update(name="vehicle.flying") for r in rows],
            "",
            "unknown attribute 'vehicle.flying' (of sample_annotation ",
        ),
        # Before, a last row [0, 0, 2] halved every projection without a word.
        (
            "calibrated_sensor",
            first("camera_intrinsic", [[250.0, 0.0, 88.0], [0.0, 250.0, 32.0], [0.0, 0.0, 2.0]]),
            "",
            "is not a camera matrix; expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]]",
        ),
        # Before, a scene of 4 samples read as 99 (its count unused).
        ("scene", first("nbr_samples", 99), ".nbr_samples", "reach 4 samples"),
    ],
)
def test_a_malformed_record_is_named_when_read(exported, tmp_path, table, change, key, message):
    root = copy_of(exported, tmp_path)
    edit_table(root, table, change)
    err = refused(root)
    assert err.file.endswith(f"{table}.json") and err.key.startswith(f"{table} ")
    assert err.key.endswith(key) and message in err.message, err.line()


def test_a_sample_chain_cut_short_is_named_by_the_scene_s_last_sample(exported, tmp_path):
    """Without scene_token and prev (both optional to the reader), a `next` of '' cut the scene
    to its first sample: before, the other three were silently not read."""
    root = copy_of(exported, tmp_path)

    def cut(rows: list[dict[str, Any]]) -> None:
        for r in rows:
            r.pop("scene_token"), r.pop("prev")
        rows[0]["next"] = ""

    edit_table(root, "sample", cut)
    err = refused(root)
    assert err.file.endswith("scene.json") and err.key.endswith(".last_sample_token")
    assert "(1 in the chain); a chain cut short (a next of '') would lose" in err.message


def test_a_missing_camera_keyframe_says_which_channels_the_sample_has(exported, tmp_path):
    """Before: 'no keyframe image for CAM_FRONT', not that the sensor was CAM_FRONT_WIDE."""
    root = copy_of(exported, tmp_path)
    edit_table(
        root,
        "sensor",
        lambda rows: [
            r.update(channel="CAM_FRONT_WIDE") for r in rows if r["channel"] == "CAM_FRONT"
        ],
    )
    err = refused(root)
    assert err.file.endswith("sample_data.json") and err.key.startswith("sample ")
    assert err.message.startswith(
        "no keyframe image for CAM_FRONT (its keyframe sample_data are of CAM_BACK, "
        "CAM_BACK_LEFT, CAM_BACK_RIGHT, CAM_FRONT_LEFT, CAM_FRONT_RIGHT, CAM_FRONT_WIDE, LIDAR_TOP)"
    )


# --- malformed images ------------------------------------------------------------------------


def _grey(path: Path) -> None:
    cv2.imwrite(str(path), cv2.imread(str(path), cv2.IMREAD_GRAYSCALE))


def _alpha(path: Path) -> None:
    png = cv2.imencode(".png", cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2BGRA))[1]
    path.write_bytes(png.tobytes())


@pytest.mark.parametrize(
    ("spoil", "message"),
    [
        (_grey, "is a one-channel grayscale image (mode L); camera images are colour"),
        (_alpha, "has an alpha channel (mode RGBA); camera images are colour without alpha"),
        (lambda p: p.write_bytes(b""), "is empty (0 bytes); sample_data "),
        (lambda p: p.write_bytes(b"\xff\xd8 not a jpeg \xff\xd9"), "unreadable image (not an"),
    ],
)
def test_a_bad_camera_image_is_named_when_read(exported, tmp_path, spoil, message):
    """Before, a grayscale or RGBA image was read as colour and trained on; an empty or
    garbage one passed the read and stopped `train` only when its batch came."""
    root = copy_of(exported, tmp_path)
    victim = sorted((root / "samples" / "CAM_FRONT").glob("*.jpg"))[0]
    spoil(victim)
    err = refused(root)
    assert err.file == str(victim) and err.key.startswith("sample ")
    assert message in err.message, err.line()


def test_images_of_another_size_than_their_sample_data_declare_are_named(exported, tmp_path):
    """All six views resized alike passed the loader's one-size check, and their intrinsics
    (for the declared 176x64) were applied to 88x32 images: every projection off by 2x."""
    root = copy_of(exported, tmp_path)
    for path in (root / "samples").rglob("*.jpg"):
        cv2.imwrite(str(path), cv2.resize(cv2.imread(str(path)), (88, 32)))
    err = refused(root)
    assert err.message.startswith("is 88x32 pixels, yet sample_data ")
    assert "declares 176x64 (width x height), the size its camera_intrinsic is for" in err.message


# --- on the command line -----------------------------------------------------------------------


def test_the_command_line_prints_one_line_and_exits_2(cli, exported, tmp_path):
    root = copy_of(exported, tmp_path)
    edit_table(root, "sample_annotation", first("visibility_token", "9"))
    nuscenes = ["--set", "data.source=nuscenes", "--set", f"data.nuscenes_root={root}"]
    code, _, err = cli("data", "prepare", str(TINY), *nuscenes)
    line = one_error_line(err)
    assert code == 2 and line.startswith(f"error: {root / 'v1.0-mini' / 'sample_annotation.json'}")
    assert ".visibility_token: got '9'" in line


def test_a_relative_nuscenes_root_is_read_from_the_working_directory_and_written_absolute(
    tmp_path, monkeypatch
):
    """Before: a run folder's recipe.toml kept `nuscenes_root = "nusc"`, so `eval
    run/recipe.toml` from another folder looked for the data there."""
    from sparsekit.recipe import load_recipe

    recipe = tmp_path / "recipes" / "r.toml"
    recipe.parent.mkdir()
    recipe.write_text(
        f'base = "{TINY}"\n[data]\nsource = "nuscenes"\nnuscenes_root = "data/nusc"\n'
    )
    monkeypatch.chdir(tmp_path)
    assert load_recipe(recipe).data.nuscenes_root == str(tmp_path / "data" / "nusc")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    home = load_recipe(recipe, ["data.nuscenes_root='~/nusc'"]).data.nuscenes_root
    assert home == str(tmp_path / "home" / "nusc")


def test_check_looks_for_the_nuscenes_table_folder(cli, exported, tmp_path, monkeypatch):
    """Before: `sparsekit check` passed a recipe whose nuscenes_root held no dataset; the
    mistake showed only when `train` or `eval` read it."""
    monkeypatch.chdir(tmp_path)
    nuscenes = ["--set", "data.source=nuscenes", "--set", "data.nuscenes_root=nusc"]
    # A warning: the recipe is valid, and may be checked where its data is not (yet).
    with pytest.warns(UserWarning) as caught:
        code, out, _ = cli("check", str(TINY), *nuscenes)
    assert code == 0 and f'nuscenes_root = "{tmp_path / "nusc"}"' in out
    assert [str(w.message) for w in caught] == [
        f"{tmp_path / 'nusc' / 'v1.0-mini'}: no such nuScenes table folder; set "
        "data.nuscenes_root to the folder that holds samples/ and v1.0-mini/*.json "
        "('v1.0-mini': data.nuscenes_version) (before train or eval read it)"
    ]
    (tmp_path / "nusc").symlink_to(exported)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        code, out, _ = cli("check", str(TINY), *nuscenes)
    assert code == 0 and f'nuscenes_root = "{tmp_path / "nusc"}"' in out
