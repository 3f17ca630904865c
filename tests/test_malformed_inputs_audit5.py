"""Malformed input on the command line, fifth audit: names, nuScenes tables, output folders,
run folders and bench counts. Every case exits with 2 and prints one `error:` line naming the
file or option, the field, the bad value and what is valid, before any work starts, and
nothing already written is lost."""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path

import pytest
from malformed import (
    MICRO,
    OUT_COMMANDS,
    TINY,
    export_dataset,
    grid_file,
    one_error_line,
    recipe,
    train_micro,
)

# --- names ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("name", "shown"), [("a\\nb", "'\\n'"), ("a\\tb", "'\\t'"), ("a\\u2028b", "'\\u2028'")]
)
def test_a_recipe_name_with_a_control_character_is_refused(cli, tmp_path, name, shown):
    path = recipe(tmp_path, f'name = "{name}"\n')
    code, _, err = cli("check", path)
    assert code == 2 and one_error_line(err) == (
        f"error: {path}: name: 'a{shown[1:-1]}b' holds {shown}, a control character or line "
        "break; give a name of printable characters on one line"
    )


def test_a_grid_name_with_a_control_character_is_refused(cli, tmp_path):
    path = grid_file(tmp_path, top='name = "abl\\n1"\n')
    code, _, err = cli("grid", path, "--list")
    assert code == 2 and one_error_line(err) == (
        f"error: {path}: name: 'abl\\n1' holds '\\n', a control character or line break; give a "
        "name of printable characters on one line"
    )


def test_a_row_name_ending_in_a_newline_is_refused(cli, tmp_path):
    """The row-name pattern ended in `$`, which also matches before a final newline."""
    path = grid_file(tmp_path, rows='[[rows]]\nname = "dense\\n"\n')
    code, _, err = cli("grid", path, "--list")
    assert code == 2 and one_error_line(err).startswith(
        f"error: {path}: rows[0].name: 'dense\\n' is not a run-folder name; use letters"
    )


# --- nuScenes tables ------------------------------------------------------------------------


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    """A nuScenes export of the synthetic world: one train and one val scene of two frames."""
    return export_dataset(tmp_path_factory.mktemp("nuscenes"))


def prepare(cli, root: Path) -> tuple[int, str]:
    """`sparsekit data prepare` of the tiny recipe on the dataset at `root`."""
    nuscenes = ["--set", "data.source=nuscenes", "--set", f"data.nuscenes_root={root}"]
    code, _, err = cli("data", "prepare", str(TINY), *nuscenes)
    return code, err


def spoilt(dataset: Path, tmp_path: Path, table: str, field: str, value) -> tuple[Path, str]:
    """A copy of the dataset whose first `table` record has `field` set to `value`; the copy's
    root and that record's token."""
    root = tmp_path / "ds"
    shutil.copytree(dataset, root)
    path = root / "v1.0-mini" / f"{table}.json"
    rows = json.loads(path.read_text())
    rows[0][field] = value
    path.write_text(json.dumps(rows))
    return root, rows[0]["token"]


@pytest.mark.filterwarnings("error::RuntimeWarning")  # numpy's overflow warnings, before
@pytest.mark.parametrize(
    ("table", "field", "value", "valid"),
    [
        ("sample_annotation", "size", [1e308, 4.0, 1.5], "3 finite numbers of metres"),
        ("sample_annotation", "translation", [1e308, 0.0, 0.0], "3 finite numbers of metres"),
        ("ego_pose", "translation", [0.0, -1e308, 0.0], "3 finite numbers of metres"),
        ("calibrated_sensor", "translation", [1e308, 0.0, 1.0], "3 finite numbers of metres"),
        ("sample_annotation", "velocity", [1e308, 0.0, 0.0], "3 numbers [vx, vy, vz] in m/s"),
    ],
)
def test_a_metre_value_beyond_any_map_is_named(cli, tmp_path, dataset, table, field, value, valid):
    """Before, these were read (with numpy overflow warnings, or silently as infinite
    extrinsics) and failed, if at all, far from the table that held them."""
    root, token = spoilt(dataset, tmp_path, table, field, value)
    code, err = prepare(cli, root)
    line = one_error_line(err)
    assert code == 2 and line.startswith(
        f"error: {root / 'v1.0-mini' / f'{table}.json'}: {table} {token}.{field}: got "
        f"{value!r}; expected {valid}"
    )
    assert line.endswith("of magnitude at most 1,000,000")


@pytest.mark.parametrize(
    ("table", "field", "target"),
    [
        ("calibrated_sensor", "sensor_token", "sensor"),
        ("instance", "category_token", "category"),
        ("sample_annotation", "instance_token", "instance"),
        ("sample_data", "ego_pose_token", "ego_pose"),
        ("scene", "first_sample_token", "sample"),
    ],
)
def test_a_dangling_reference_names_its_field(cli, tmp_path, dataset, table, field, target):
    """Before, these named the record that refers but not the field that does."""
    root, token = spoilt(dataset, tmp_path, table, field, "nope")
    code, err = prepare(cli, root)
    assert code == 2 and one_error_line(err) == (
        f"error: {root / 'v1.0-mini' / f'{target}.json'}: {table} {token}.{field}: refers to "
        f"{target} 'nope', which does not exist"
    )


def test_an_image_filename_naming_the_dataset_folder_is_refused(cli, tmp_path, dataset):
    """An empty filename named the dataset root, which exists: the reader took it for an image."""
    root, token = spoilt(dataset, tmp_path, "sample_data", "filename", "")
    code, err = prepare(cli, root)
    line = one_error_line(err)
    assert code == 2 and line.startswith(f"error: {root}: sample ")
    assert line.endswith(
        f": is a folder, not an image; sample_data {token}.filename '' names it (relative to "
        "data.nuscenes_root); give the path of its JPEG"
    )


# --- output folders -------------------------------------------------------------------------


@pytest.fixture
def unwritable(monkeypatch):
    """Every folder refuses new entries, as a read-only mount does (root ignores chmod)."""

    def refuse(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(tempfile, "mkdtemp", refuse)


@pytest.mark.parametrize("args", OUT_COMMANDS)
def test_an_out_that_cannot_be_made_is_named_before_any_work(cli, tmp_path, unwritable, args):
    """Before, each command did its work (or part of it) and died making the folder with a
    traceback."""
    shard = tmp_path / "shard"
    shard.mkdir()
    (shard / "results.jsonl").write_text('{"run": "dense-s0", "row": "dense", "row_index": 0}\n')
    out = tmp_path / "out"
    values = {"{recipe}": recipe(tmp_path), "{grid}": grid_file(tmp_path), "{shard}": str(shard)}
    values["{out}"] = str(out)
    for key, value in values.items():
        args = [a.replace(key, value) for a in args]
    code, _, err = cli(*args)
    assert code == 2 and one_error_line(err) == (
        f"error: {out}: cannot be written (Permission denied in {tmp_path}); give --out a "
        "folder you can write"
    )
    assert not out.exists()


def test_a_sweep_plot_in_a_folder_that_cannot_be_made_is_named_before_timing(
    cli, tmp_path, unwritable
):
    plot = tmp_path / "plots" / "s.png"
    code, _, err = cli("bench", recipe(tmp_path), "--sweep", "tokens", "--plot", str(plot))
    assert code == 2 and one_error_line(err) == (
        f"error: {plot.parent}: cannot be written (Permission denied in {tmp_path}); give "
        "--plot a file in a folder you can write"
    )


def test_export_refuses_a_folder_holding_another_dataset_s_images(cli, tmp_path, dataset):
    """An export of another version into a dataset's folder wrote its images over the ones the
    dataset's tables name (synthetic scenes are named by split and index)."""
    root = tmp_path / "ds"
    shutil.copytree(dataset, root)
    image = next((root / "samples" / "CAM_FRONT").iterdir())
    before = image.read_bytes()
    code, _, err = cli("data", "export", recipe(tmp_path), "--out", str(root), "--version", "v2")
    assert code == 2 and one_error_line(err) == (
        f"error: {root / 'samples'}: already holds the images of another dataset, which this "
        "export would overwrite; give a new --out"
    )
    assert image.read_bytes() == before and not (root / "v2").exists()


# --- run folders ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    """A one-step micro run folder (final.pt, last.pt, recipe.toml, metrics.jsonl)."""
    return train_micro(tmp_path_factory.mktemp("trained"))


def contents(folder: Path) -> dict[str, bytes | None]:
    return {p.name: p.read_bytes() if p.is_file() else None for p in folder.iterdir()}


@pytest.mark.parametrize("name", ["recipe.toml", "metrics.jsonl", "last.pt"])
def test_a_folder_where_a_run_writes_a_file_is_named(cli, tmp_path, trained, name):
    """Before, training (or resuming) ran until it wrote there and died with a traceback."""
    run = tmp_path / "run"
    shutil.copytree(trained, run)
    (run / name).unlink()
    (run / name).mkdir()
    before = contents(run)
    cache = ["--set", f"data.cache_dir={trained.parent / 'cache'}"]
    code, _, err = cli("train", str(MICRO), "--out", str(run), "--resume", *cache)
    assert code == 2 and one_error_line(err) == (
        f"error: {run / name}: is a folder where a run writes its {name}; move it away, or give "
        "a new --out"
    )
    assert contents(run) == before


def test_resuming_with_another_recipe_is_refused_by_the_checkpoint_s_recipe(cli, tmp_path, trained):
    """Without the folder's recipe.toml, a resume with another learning rate continued the run
    silently (and wrote the new recipe as the run's): last.pt keeps the run's recipe too."""
    run = tmp_path / "run"
    shutil.copytree(trained, run)
    (run / "recipe.toml").unlink()
    before = contents(run)
    sets = ["--set", "train.lr=1e-2", "--set", f"data.cache_dir={trained.parent / 'cache'}"]
    code, _, err = cli("train", str(MICRO), "--out", str(run), "--resume", *sets)
    assert code == 2 and one_error_line(err).startswith(
        f"error: {run / 'last.pt'}: train.lr: the run was started with 0.0004, this recipe has "
        "0.01; --resume continues the same run, so a changed recipe needs a new --out"
    )
    assert contents(run) == before


# --- option counts --------------------------------------------------------------------------


@pytest.mark.parametrize("option", ["--repeats", "--warmup"])
def test_a_bench_round_count_beyond_any_benchmark_is_refused(cli, tmp_path, option):
    """Before, 10^20 rounds ran for ever (--warmup without even a progress bar)."""
    code, _, err = cli("bench", recipe(tmp_path), option, "100000000000000000000")
    assert code == 2 and one_error_line(err) == (
        f"error: {option}: 100000000000000000000 rounds are too many; use at most 10000"
    )


def test_a_worker_count_beyond_any_machine_is_refused(cli, tmp_path):
    code, _, err = cli("data", "prepare", recipe(tmp_path), "--workers", "100000000000")
    assert code == 2 and one_error_line(err) == (
        "error: --workers: 100000000000 is too many; use 0 (all CPUs) to 1024"
    )
