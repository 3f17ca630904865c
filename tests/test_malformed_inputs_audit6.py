"""Malformed input on the command line, sixth audit: text that is not plain UTF-8 (a byte-order
mark, UTF-16, a stray byte), nesting too deep to parse, files that are pipes, `--set` values
that start like TOML but are not, checkpoints of tensors torch cannot check, repeated keys in
nuScenes tables and spoilt recipes of a grid's run folders. Every case exits with 2 and prints
one `error:` line naming the file, the field and what is valid, and nothing already written is
lost."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest
import torch
from malformed import BOX, MICRO, ROOT, TINY, export_dataset, recipe, refused

from sparsekit.errors import UserError
from sparsekit.train.build import read_checkpoint

DEEP = "[" * 5000 + "]" * 5000


# --- recipe and grid text -------------------------------------------------------------------


def test_a_recipe_nested_too_deeply_is_named(cli, tmp_path):
    path = recipe(tmp_path, f"x = {DEEP}\n")
    assert refused(cli, "check", path) == (
        f"error: {path}: TOML nested too deeply to read; a recipe nests tables and arrays a few "
        "levels deep"
    )


def test_a_grid_nested_too_deeply_is_named(cli, tmp_path):
    path = tmp_path / "grid.toml"
    path.write_text("x = " + "{a = " * 1000 + "1" + "}" * 1000 + "\n", encoding="utf-8")
    assert refused(cli, "grid", str(path), "--list").startswith(
        f"error: {path}: TOML nested too deeply to read"
    )


def test_a_recipe_with_a_utf8_byte_order_mark_is_named(cli, tmp_path):
    path = tmp_path / "r.toml"
    path.write_text(f'base = "{TINY}"\n', encoding="utf-8-sig")
    assert refused(cli, "check", str(path)) == (
        f"error: {path}: starts with a byte-order mark (U+FEFF), which TOML does not allow; save "
        "the file as UTF-8 without a BOM"
    )


def test_a_utf16_recipe_is_named_as_utf16(cli, tmp_path):
    path = tmp_path / "r.toml"
    path.write_text(f'base = "{TINY}"\n', encoding="utf-16")
    assert refused(cli, "check", str(path)) == (
        f"error: {path}: cannot read (UnicodeDecodeError); give a UTF-8 TOML file (it is UTF-16: "
        "it starts with a UTF-16 byte-order mark)"
    )


def test_a_byte_that_is_not_utf8_is_named_with_its_line(cli, tmp_path):
    path = tmp_path / "r.toml"
    path.write_bytes(f'base = "{TINY}"\n'.encode() + b'name = "caf\xe9"\n')
    offset = len(f'base = "{TINY}"\n'.encode()) + len(b'name = "caf')
    assert refused(cli, "check", str(path)) == (
        f"error: {path}: cannot read (UnicodeDecodeError); give a UTF-8 TOML file (byte 0xe9 "
        f"at line 2 (byte offset {offset}) is no UTF-8 character)"
    )


# --- pipes where a file belongs -------------------------------------------------------------

PIPE = "is a named pipe (FIFO) or a process substitution, not a file"
posix_only = pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="named pipes are POSIX")


@posix_only
def test_a_recipe_that_is_a_fifo_is_refused_not_waited_on(cli, tmp_path):
    fifo = tmp_path / "r.toml"
    os.mkfifo(fifo)
    assert refused(cli, "check", str(fifo)) == (
        f"error: {fifo}: {PIPE}; give the path of a UTF-8 TOML file"
    )


@posix_only
def test_a_recipe_given_by_process_substitution_is_named_by_its_own_path(cli):
    read, write = os.pipe()  # what `<(cat r.toml)` passes: /dev/fd/N
    try:
        line = refused(cli, "check", f"/dev/fd/{read}")
    finally:
        os.close(read)
        os.close(write)
    assert line == f"error: /dev/fd/{read}: {PIPE}; give the path of a UTF-8 TOML file"


@posix_only
def test_a_base_that_is_a_fifo_is_named_as_one(cli, tmp_path):
    os.mkfifo(tmp_path / "base.toml")
    path = tmp_path / "r.toml"
    path.write_text('base = "base.toml"\n', encoding="utf-8")
    assert refused(cli, "check", str(path)).startswith(
        f"error: {path}: base: base file 'base.toml' {PIPE} (looked at {tmp_path / 'base.toml'})"
    )


@posix_only
@pytest.mark.parametrize("command", ["grid", "demo"])
def test_a_grid_that_is_a_fifo_is_refused_before_any_work(cli, tmp_path, command):
    fifo = tmp_path / "grid.toml"
    os.mkfifo(fifo)
    out = tmp_path / "out"
    args = ["grid", str(fifo)] if command == "grid" else ["demo", "--grid", str(fifo)]
    assert refused(cli, *args, "--out", str(out)) == (
        f"error: {fifo}: {PIPE}; give the path of a UTF-8 TOML file"
    )
    assert not out.exists()


def test_a_demo_grid_that_is_a_folder_is_not_called_missing(cli, tmp_path):
    out = tmp_path / "out"
    line = refused(cli, "demo", "--grid", str(tmp_path), "--out", str(out))
    assert line == f"error: {tmp_path}: cannot read (IsADirectoryError); give a UTF-8 TOML file"
    assert not out.exists()


# --- --set values ---------------------------------------------------------------------------


@pytest.mark.parametrize("value", ["[1,", '"abc', "'abc", "{a = 1"])
def test_a_set_value_that_starts_like_toml_but_is_not_is_refused(cli, tmp_path, value):
    line = refused(cli, "check", recipe(tmp_path), "--set", f"name={value}")
    assert line == (
        f"error: --set: {f'name={value}'!r}: the value starts like a TOML array, table or "
        "string but is not valid TOML; close its brackets and quotes, or quote a string that "
        "starts with one (KEY='[...')"
    )


def test_a_plain_string_with_a_bracket_inside_is_still_a_string(cli, tmp_path):
    code, out, _ = cli("check", recipe(tmp_path), "--set", "name=run[1]")
    assert code == 0 and 'name = "run[1]"' in out


def test_a_set_value_nested_too_deeply_is_named(cli, tmp_path):
    line = refused(cli, "check", recipe(tmp_path), "--set", f"strategy.tokens.layers={DEEP}")
    assert line == (
        "error: --set: strategy.tokens.layers=...: the value is nested too deeply to read; "
        "give a value a few levels deep"
    )


# --- checkpoints ----------------------------------------------------------------------------


def test_a_checkpoint_tensor_without_values_is_named(cli, tmp_path):
    ckpt = tmp_path / "c.pt"
    torch.save({"model": {"anchors": torch.empty(200, 3, device="meta")}}, ckpt)
    out = tmp_path / "out"
    line = refused(cli, "eval", recipe(tmp_path), "--checkpoint", str(ckpt), "--out", str(out))
    assert line == (
        f"error: {ckpt}: anchors: holds a tensor without values (on the meta device); give a "
        "checkpoint written by sparsekit train (or a state dict saved with torch.save)"
    )
    assert not out.exists()


def test_a_checkpoint_of_8_bit_floats_is_checked_for_finite_values(tmp_path):
    ckpt = tmp_path / "c.pt"
    weights = torch.tensor([0.5, float("nan")]).to(torch.float8_e4m3fn)
    torch.save({"model": {"w": weights[:1], "b": weights}}, ckpt)
    with pytest.raises(UserError, match="holds NaN or infinite values") as err:
        read_checkpoint(ckpt)
    assert err.value.key == "b"
    torch.save({"model": {"w": weights[:1]}}, ckpt)
    assert read_checkpoint(ckpt)["model"]["w"].dtype == torch.float8_e4m3fn


# --- nuScenes tables ------------------------------------------------------------------------


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    return export_dataset(tmp_path_factory.mktemp("nuscenes6"))


def prepare_spoilt(cli, tmp_path: Path, dataset: Path, table: str, spoil) -> tuple[str, Path]:
    """`data prepare` of a copy of `dataset` whose `table` is rewritten by `spoil(text)`."""
    root = tmp_path / "ds"
    shutil.copytree(dataset, root)
    path = root / "v1.0-mini" / f"{table}.json"
    spoil(path)
    nuscenes = ["--set", "data.source=nuscenes", "--set", f"data.nuscenes_root={root}"]
    cache = ["--set", f"data.cache_dir={tmp_path / 'cache'}"]
    return refused(cli, "data", "prepare", str(TINY), *nuscenes, *cache), path


def test_a_repeated_key_in_a_nuscenes_record_is_named_not_silently_dropped(cli, tmp_path, dataset):
    def spoil(path: Path) -> None:
        rows = json.loads(path.read_text())
        text = json.dumps(rows[:1])[1:-2] + ', "prev": "x"}'  # the first record, prev twice
        path.write_text("[" + text + ", " + json.dumps(rows[1:])[1:])

    line, path = prepare_spoilt(cli, tmp_path, dataset, "sample", spoil)
    assert line == (
        f"error: {path}: sample[0].prev: repeated in its object; give each key once (JSON "
        "readers keep only the last)"
    )


def test_a_nuscenes_table_nested_too_deeply_is_named(cli, tmp_path, dataset):
    def spoil(path: Path) -> None:
        path.write_text(f"[{DEEP}]")

    line, path = prepare_spoilt(cli, tmp_path, dataset, "sample", spoil)
    assert line == f"error: {path}: sample: unreadable JSON: nested too deeply to read"


@pytest.mark.parametrize(
    ("encoding", "message"),
    [
        ("utf-8-sig", "unreadable JSON: starts with a byte-order mark (U+FEFF)"),
        ("utf-16", "unreadable JSON: not UTF-8: it is UTF-16: it starts with a UTF-16 byte-order"),
    ],
)
def test_a_nuscenes_table_not_in_plain_utf8_is_named(cli, tmp_path, dataset, encoding, message):
    def spoil(path: Path) -> None:
        path.write_text(path.read_text(encoding="utf-8"), encoding=encoding)

    line, path = prepare_spoilt(cli, tmp_path, dataset, "sample", spoil)
    assert line.startswith(f"error: {path}: sample: {message}")


# --- box files ------------------------------------------------------------------------------


def box_files(tmp_path: Path) -> tuple[Path, Path]:
    gt, pred = tmp_path / "gt.json", tmp_path / "pred.json"
    gt.write_text(json.dumps({"meta": {}, "results": {"s1": [BOX]}}))
    pred.write_text(json.dumps({"meta": {}, "results": {"s1": [BOX | {"detection_score": 0.5}]}}))
    return gt, pred


def test_a_submission_with_a_byte_order_mark_is_named(cli, tmp_path):
    gt, pred = box_files(tmp_path)
    pred.write_text(pred.read_text(), encoding="utf-8-sig")
    assert refused(cli, "metrics", "--gt", str(gt), "--pred", str(pred)) == (
        f"error: {pred}: invalid JSON: starts with a byte-order mark (U+FEFF), which JSON does "
        "not allow; save the file as UTF-8 without a BOM"
    )


def test_a_submission_byte_that_is_not_utf8_is_named_with_its_line(cli, tmp_path):
    gt, pred = box_files(tmp_path)
    text = pred.read_bytes()
    pred.write_bytes(b"\n" + text.replace(b'"car"', b'"c\xe4r"'))
    offset = 1 + text.index(b'"car"') + 2
    assert refused(cli, "metrics", "--gt", str(gt), "--pred", str(pred)) == (
        f"error: {pred}: not a UTF-8 text file: byte 0xe4 at line 2 (byte offset {offset}) is "
        "no UTF-8 character; save it as UTF-8"
    )


# --- grid run folders -----------------------------------------------------------------------


def test_resuming_a_grid_over_a_spoilt_run_recipe_is_named_and_keeps_it(cli, tmp_path):
    grid = tmp_path / "grid.toml"
    grid.write_text(
        f'name = "t"\nrecipe = "{MICRO}"\nseeds = [0]\n[pretrain]\nrecipe = "{MICRO}"\n'
        f'[bench]\nrecipe = "{MICRO}"\n[[rows]]\nname = "dense"\n',
        encoding="utf-8",
    )
    stored = tmp_path / "out" / "pretrain" / "recipe.toml"
    stored.parent.mkdir(parents=True)
    stored.write_text("x = [\n", encoding="utf-8")
    line = refused(cli, "grid", str(grid), "--out", str(tmp_path / "out"), "--resume", "--quiet")
    assert line == (
        f"error: {stored}: cannot read the recipe this run was started with (TOMLDecodeError); "
        "delete the run folder to redo the run"
    )
    assert stored.read_text(encoding="utf-8") == "x = [\n"
    assert sorted(p.name for p in stored.parent.iterdir()) == ["recipe.toml"]


def test_the_shipped_checkpoint_still_passes_the_checks(tmp_path):
    assert read_checkpoint(ROOT / "checkpoints" / "tiny-dense.pt")["model"]
