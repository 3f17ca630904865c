"""`sparsekit data prepare|export RECIPE`: generate a recipe's data, write it as nuScenes."""

from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
RECIPE = str(ROOT / "recipes" / "tiny" / "dense.toml")


def tiny(cache: Path) -> list[str]:
    return [
        "--set",
        f"data.cache_dir={cache}",
        "--set",
        "data.train_scenes=1",
        "--set",
        "data.val_scenes=1",
        "--set",
        "data.frames_per_scene=1",
    ]


def prepare_from(cli, root: Path, *extra: str) -> tuple[int, str, str]:
    """`sparsekit data prepare` of the tiny recipe read from the nuScenes dataset at `root`."""
    source = ["--set", "data.source=nuscenes", "--set", f"data.nuscenes_root={root}"]
    return cli("data", "prepare", RECIPE, *source, *extra)


def test_export_writes_a_dataset_the_reader_accepts(cli, tmp_path):
    code, out, _ = cli("data", "export", RECIPE, "--out", str(tmp_path / "ds"), *tiny(tmp_path))
    assert code == 0, out
    assert "train: 1 scenes, 1 frames" in out and "val: 1 scenes, 1 frames" in out
    code, out, _ = prepare_from(cli, tmp_path / "ds")
    assert code == 0 and "val: 1 scenes" in out


def test_missing_dataset_is_one_line_and_exit_2(cli, tmp_path):
    code, _, err = prepare_from(cli, tmp_path / "nope")
    assert code == 2 and err.startswith("error: ") and "v1.0-mini" in err
    assert len(err.strip().splitlines()) == 1


def test_a_split_naming_no_scene_names_the_recipe(cli, tmp_path):
    code, _, _ = cli("data", "export", RECIPE, "--out", str(tmp_path / "ds"), *tiny(tmp_path))
    assert code == 0
    code, _, err = prepare_from(cli, tmp_path / "ds", "--set", "data.val_split=scene-0103")
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert err.startswith(f"error: {RECIPE}: data.val_split: 'scene-0103' is not a scene of ")
