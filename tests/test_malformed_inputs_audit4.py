"""Malformed input on the command line, fourth audit: every case exits with 2 and prints one
`error:` line naming the file or option, the field, the bad value and what is valid, before any
work starts, and nothing already written is lost."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from malformed import MICRO, one_error_line, recipe

# A home folder `~name/...` names that no machine has.
NO_USER = "~sparsekit-no-such-user"

# --- strategy sites -------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("strategy", "stream", "table", "shown", "valid"),
    [
        # A repeated site dropped one of its two ratios without a word.
        ("random", "tokens", "layers = [3, 3]\nratios = [0.5, 0.4]\n", "[3, 3]", "[3]"),
        # Unsorted sites paired the ratios with depth otherwise than written (0.4 at block 2,
        # 0.5 at block 4: increasing with depth, which ratios written in order may not do).
        ("random", "tokens", "layers = [4, 2]\nratios = [0.5, 0.4]\n", "[4, 2]", "[2, 4]"),
        ("store3d", "queries", "layers = [2, 1]\n", "[2, 1]", "[1, 2]"),
        # ToC3D sorted its stage starts itself, so its ratios went to other stages.
        ("toc3d", "tokens", "layers = [4, 1]\nratios = [0.7, 0.5]\n", "[4, 1]", "[1, 4]"),
    ],
)
def test_site_layers_that_repeat_or_are_unsorted_are_refused(
    cli, tmp_path, strategy, stream, table, shown, valid
):
    text = f'[strategy]\nname = "{strategy}"\ntkr = 0.5\n[strategy.{stream}]\n{table}'
    code, _, err = cli("check", recipe(tmp_path, text))
    assert code == 2 and one_error_line(err).endswith(
        f"r.toml: strategy.{stream}.layers: {shown} is not strictly increasing; give each site "
        f"once, in order of depth, e.g. {valid}"
    )


# --- --set ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        # The file does not set model.vit.dim (the preset does), so the --set made it a table.
        ("model.vit.dim.x=1", "model.vit.dim: got a table; expected an integer"),
    ],
)
def test_a_set_that_makes_a_key_a_table_is_named(cli, tmp_path, text, expected):
    path = recipe(tmp_path)
    code, _, err = cli("check", path, "--set", text)
    assert code == 2 and one_error_line(err).startswith(f"error: {path} (--set {text}): {expected}")


def test_a_set_key_in_quotes_is_refused_as_no_recipe_key(cli, tmp_path):
    """Audit 10: was `"train": unknown key; did you mean 'train'?` (the quotes read as part of
    the key's name)."""
    code, _, err = cli("check", recipe(tmp_path), "--set", '"train".steps=1')
    assert code == 2 and one_error_line(err).startswith(
        "error: --set: '\"train\".steps=1': '\"train\"' is no recipe key; write KEY as unquoted"
    )


# --- paths the file system cannot look at ---------------------------------------------------


def test_a_recipe_name_too_long_for_the_file_system_is_named(cli, tmp_path):
    path = tmp_path / ("r" * 300 + ".toml")
    code, _, err = cli("check", str(path))
    assert code == 2 and one_error_line(err) == (
        f"error: {path}: cannot read (File name too long); give the path of a UTF-8 TOML file"
    )


def test_a_base_name_too_long_for_the_file_system_is_named(cli, tmp_path):
    base = "b" * 300 + ".toml"
    path = tmp_path / "r.toml"
    path.write_text(f'base = "{base}"\n')
    code, _, err = cli("check", str(path))
    assert code == 2 and one_error_line(err).startswith(
        f"error: {path}: base: base file {base!r} cannot be looked at (File name too long) "
        f"(looked at {tmp_path / base}); give the path of a TOML file"
    )


def test_a_recipe_that_is_a_symlink_loop_is_named(cli, tmp_path):
    (tmp_path / "a.toml").symlink_to(tmp_path / "b.toml")
    (tmp_path / "b.toml").symlink_to(tmp_path / "a.toml")
    code, _, err = cli("check", str(tmp_path / "a.toml"))
    line = one_error_line(err)
    assert code == 2 and line.startswith(f"error: {tmp_path / 'a.toml'}: cannot ")
    assert line.endswith("give the path of a TOML file") or "UTF-8 TOML file" in line


def test_an_init_that_is_a_symlink_loop_is_named_by_train(cli, tmp_path):
    (tmp_path / "a.pt").symlink_to(tmp_path / "b.pt")
    (tmp_path / "b.pt").symlink_to(tmp_path / "a.pt")
    path = recipe(tmp_path, '[train]\ninit = "a.pt"\n')
    code, out, _ = cli("check", path)
    assert code == 0 and f'init = "{tmp_path / "a.pt"}"' in out
    run = tmp_path / "run"
    code, _, err = cli("train", path, "--out", str(run))
    assert code == 2 and one_error_line(err) == (
        f"error: {tmp_path / 'a.pt'}: checkpoint not found; give the path of a .pt file"
    )
    assert not (run / "last.pt").exists()


@pytest.mark.parametrize(
    ("override", "key"),
    [('train.init="a\\u0000b.pt"', "train.init"), ('data.cache_dir="a\\u0000b"', "data.cache_dir")],
)
def test_a_path_with_a_nul_character_is_refused(cli, tmp_path, override, key):
    path = recipe(tmp_path)
    code, _, err = cli("data", "prepare", path, "--set", override)
    assert code == 2 and one_error_line(err) == (
        f"error: {path} (--set {override}): {key}: got 'a\\x00b{'.pt' if 'init' in key else ''}'"
        ", which holds a NUL character; remove it"
    )


@pytest.mark.parametrize(
    ("text", "key", "valid"),
    [
        (
            f'[train]\ninit = "{NO_USER}/c.pt"\n',
            "train.init",
            "give the checkpoint's path relative to the recipe, or an absolute one",
        ),
        (
            f'[data]\ncache_dir = "{NO_USER}/cache"\n',
            "data.cache_dir",
            "give an absolute path, or leave it empty for $SPARSEKIT_CACHE",
        ),
    ],
)
def test_a_home_folder_of_an_unknown_user_is_named(cli, tmp_path, text, key, valid):
    path = recipe(tmp_path, text)
    code, _, err = cli("data", "prepare", path)
    value = text.split('"')[1]
    assert code == 2 and one_error_line(err) == (
        f"error: {path}: {key}: {value!r} names a home folder this machine does not know; {valid}"
    )


# --- grids ----------------------------------------------------------------------------------


def grid_file(
    tmp_path: Path, bench: str = "", rows: str = '[[rows]]\nname = "dense"\n', pretrain: str = ""
) -> str:
    path = tmp_path / "grid.toml"
    path.write_text(
        f'recipe = "{MICRO}"\nseeds = [0]\n[pretrain]\nrecipe = "{MICRO}"\n{pretrain}\n'
        f'[bench]\nrecipe = "{MICRO}"\n{bench}\n{rows}',
        encoding="utf-8",
    )
    return str(path)


@pytest.mark.parametrize(
    ("value", "looked_at", "what"),
    [
        ("r" * 300 + ".toml", "{here}/" + "r" * 300 + ".toml", "cannot be looked at (File name"),
        (f"{NO_USER}/r.toml", f"{{here}}/{NO_USER}/r.toml", "not found"),
        ("loop.toml", "{here}/loop.toml", "is a symbolic link to nothing (dangling, or a loop)"),
    ],
)
def test_a_row_recipe_the_file_system_cannot_look_at_is_named(
    cli, tmp_path, value, looked_at, what
):
    (tmp_path / "loop.toml").symlink_to(tmp_path / "loop.toml")
    path = grid_file(tmp_path, rows=f'[[rows]]\nname = "dense"\nrecipe = "{value}"\n')
    code, _, err = cli("grid", path, "--list")
    line = one_error_line(err)
    assert code == 2 and line.startswith(f"error: {path}: rows[0].recipe: file {value!r} {what}")
    assert f"(looked at {looked_at.format(here=tmp_path)})" in line


@pytest.mark.parametrize(
    ("where", "text", "key", "shown"),
    [
        ("rows", '[[rows]]\nname = "dense"\nrecipe = "a\\u0000b"\n', "rows[0].recipe", "'a\\x00b'"),
        (
            "rows",
            '[[rows]]\nname = "d"\nbench_recipe = "\\u0000"\n',
            "rows[0].bench_recipe",
            "'\\x00'",
        ),
        ("pretrain", 'checkpoint = "c\\u0000.pt"\n', "pretrain.checkpoint", "'c\\x00.pt'"),
    ],
)
def test_a_grid_path_with_a_nul_character_is_refused(cli, tmp_path, where, text, key, shown):
    path = grid_file(tmp_path, **{where: text})
    code, _, err = cli("grid", path, "--list")
    assert code == 2 and one_error_line(err) == (
        f"error: {path}: {key}: got {shown}, which holds a NUL character; remove it"
    )


@pytest.mark.parametrize(
    ("bench", "expected"),
    [
        ("warmup = -1", "bench.warmup: -1 is negative; use 0 or more"),
        ("threads = -2", "bench.threads: -2 is negative; use 0 or more"),
        # Accepted before, then refused by torch with a traceback after the first run trained.
        (
            "threads = 100000000000",
            "bench.threads: 100000000000 is too many; use 0 (torch's choice) to 1024",
        ),
        (
            "[launch]\nnproc_per_node = 100000000000",
            "launch.nproc_per_node: 100000000000 is outside [1, 1024]; use 1 or the processes "
            "each row trains with",
        ),
    ],
)
def test_a_bench_or_launch_count_out_of_range_is_named(cli, tmp_path, bench, expected):
    path = grid_file(tmp_path, bench=bench)
    code, _, err = cli("grid", path, "--list")
    assert code == 2 and one_error_line(err) == f"error: {path}: {expected}"


@pytest.mark.parametrize("nproc", ["100000000000"])
def test_an_nproc_out_of_range_is_refused(cli, tmp_path, nproc):
    code, _, err = cli("grid", grid_file(tmp_path), "--list", "--nproc", nproc)
    assert code == 2 and one_error_line(err) == (
        f"error: --nproc: {nproc} is outside [1, 1024]; use 1 or more"
    )


def test_resuming_in_the_output_of_another_grid_is_refused_and_keeps_it(cli, tmp_path):
    out = tmp_path / "other"
    out.mkdir()
    record = {
        "run": "zzz-s0",
        "row": "zzz",
        "row_index": 0,
        "seed": 0,
        "grid": "other",
        "strategy": {"name": "dense", "tkr": 1.0},
        "metrics": {"NDS": 0.4, "mAP": 0.3},
        "bench": None,
        "config_sha": "abc",
    }
    (out / "results.jsonl").write_text(json.dumps(record) + "\n")
    (out / "grid.toml").write_text('name = "other"\n')
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    code, _, err = cli("grid", grid_file(tmp_path), "--out", str(out), "--resume", "--quiet")
    assert code == 2 and one_error_line(err) == (
        f"error: {out / 'results.jsonl'}: zzz-s0: run 'zzz-s0' is of grid 'other', not of "
        "'grid'; resume a grid in its own --out, or give a new --out"
    )
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
