"""Malformed input on the command line, second audit: every case exits with 2 and prints one
`error:` line naming the file or option, the field, the bad value and what is valid, before any
work starts, and nothing already written is lost."""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "recipes" / "base" / "tiny.toml"


def recipe(tmp_path: Path, text: str = "") -> str:
    """A recipe over the tiny base with `text` on top."""
    path = tmp_path / "r.toml"
    path.write_text(f'base = "{TINY}"\n{text}', encoding="utf-8")
    return str(path)


def one_error_line(err: str) -> str:
    """The single `error:` line a user error prints (and nothing else)."""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert "Traceback" not in err
    return lines[0]


def usage_error(capsys, *args: str) -> str:
    """Run a command line argparse refuses; returns its one error line (status 2)."""
    from sparsekit.cli import main

    with pytest.raises(SystemExit) as stop:
        main(list(args))
    assert stop.value.code == 2
    return one_error_line(capsys.readouterr().err)


# --- the command line itself ----------------------------------------------------------------


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["bench", "{recipe}", "--sweep", "foo"], "--sweep: invalid choice: 'foo'"),
        (["bench", "{recipe}", "--repeats", "abc"], "--repeats: invalid int value: 'abc'"),
        (["viz", "run", "--sample", "x", "--out", "o"], "--sample: invalid int value: 'x'"),
        (["relevance", "{recipe}", "--split", "test"], "--split: invalid choice: 'test'"),
        (["data", "foo", "{recipe}"], "action: invalid choice: 'foo'"),
        (["check"], "the following arguments are required: RECIPE"),
    ],
)
def test_a_usage_error_is_one_line(capsys, tmp_path, args, expected):
    path = recipe(tmp_path)
    line = usage_error(capsys, *[a.replace("{recipe}", path) for a in args])
    assert expected in line and "--help" in line


# --- grids ----------------------------------------------------------------------------------

MICRO = ROOT / "tests" / "grid" / "micro.toml"


def grid_file(tmp_path: Path, rows: str = '[[rows]]\nname = "dense"\n') -> str:
    path = tmp_path / "grid.toml"
    path.write_text(
        f'recipe = "{MICRO}"\nseeds = [0]\n[pretrain]\nrecipe = "{MICRO}"\n'
        f'[bench]\nrecipe = "{MICRO}"\n{rows}',
        encoding="utf-8",
    )
    return str(path)


@pytest.mark.parametrize("shard", ["1_0/20", " 0/2", "\u0660/\u0662", "+0/2"])
def test_a_shard_in_anything_but_plain_digits_is_refused(cli, tmp_path, shard):
    code, _, err = cli("grid", grid_file(tmp_path), "--list", "--shard", shard)
    assert code == 2 and f"--shard: {shard!r} is not I/N" in one_error_line(err)


@pytest.mark.parametrize("listing", [True, False])
def test_a_shard_that_selects_no_run_is_refused_before_any_work(cli, tmp_path, listing):
    out = tmp_path / "out"
    args = ["--list"] if listing else ["--out", str(out), "--quiet"]
    code, _, err = cli("grid", grid_file(tmp_path), "--shard", "3/5", *args)
    line = one_error_line(err)
    assert code == 2 and "--shard: 3/5 selects none of the grid's 1 runs" in line
    assert "use I below 1" in line
    assert not out.exists()
