"""Helpers of the malformed-input audits: recipes over the tiny base, and the one error line."""

from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "recipes" / "base" / "tiny.toml"
MICRO = ROOT / "tests" / "grid" / "micro.toml"
# The commands that write an --out folder, with placeholders for the paths a test fills in.
OUT_COMMANDS = [
    ["train", "{recipe}", "--out", "{out}"],
    ["eval", "{recipe}", "--checkpoint", "c.pt", "--out", "{out}"],
    ["relevance", "{recipe}", "--out", "{out}"],
    ["viz", "run", "--sample", "0", "--out", "{out}"],
    ["data", "export", "{recipe}", "--out", "{out}"],
    ["grid", "{grid}", "--out", "{out}", "--quiet"],
    ["grid", "--merge", "{shard}", "--out", "{out}"],
]
# One car of a detection box file (the devkit's submission layout, without its score).
BOX = {
    "sample_token": "s1",
    "translation": [1.0, 2.0, 1.0],
    "size": [2.0, 4.0, 1.5],
    "rotation": [1.0, 0.0, 0.0, 0.0],
    "velocity": [0.0, 0.0],
    "detection_name": "car",
    "attribute_name": "",
}


def recipe(tmp_path: Path, text: str = "") -> str:
    """A recipe over the tiny base with `text` on top."""
    path = tmp_path / "r.toml"
    path.write_text(f'base = "{TINY}"\n{text}', encoding="utf-8")
    return str(path)


def export_dataset(root: Path) -> Path:
    """A nuScenes export of the synthetic world under `root`: one train and one val scene of
    two frames each."""
    from sparsekit.cli import main

    tiny = [f"data.cache_dir={root / 'cache'}", "data.train_scenes=1", "data.val_scenes=1"]
    tiny += ["data.frames_per_scene=2"]
    sets = [a for s in tiny for a in ("--set", s)]
    assert main(["data", "export", str(TINY), "--out", str(root / "ds"), *sets]) == 0
    return root / "ds"


def train_micro(root: Path) -> Path:
    """A one-step run folder of the micro grid recipe under `root` (final.pt, last.pt,
    recipe.toml, metrics.jsonl)."""
    from sparsekit.cli import main

    cache = f"data.cache_dir={root / 'cache'}"
    assert main(["train", str(MICRO), "--out", str(root / "run"), "--set", cache]) == 0
    return root / "run"


def one_error_line(err: str) -> str:
    """The single `error:` line a user error prints (and nothing else)."""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert "Traceback" not in err
    return lines[0]


def usage_error(capsys, *args: str) -> str:
    """The one error line of a command line argparse refuses (status 2), run in-process."""
    import pytest

    from sparsekit.cli import main

    with pytest.raises(SystemExit) as stop:
        main(list(args))
    assert stop.value.code == 2
    return one_error_line(capsys.readouterr().err)


def refused(cli, *args: str) -> str:
    """The one error line of a command that must exit with 2."""
    code, _, err = cli(*args)
    assert code == 2, err
    return one_error_line(err)


# A grid results.jsonl record of a finished, timed dense run (the audits spoil one field each).
RECORD = {"run": "dense-s0", "row": "dense", "row_index": 0, "seed": 0}
BENCH = {
    "latency_ms": {"total": 2.0, "backbone": 1.5, "decoder": 0.5},
    "dense_latency_ms": {"total": 2.0},
    "speedup": 1.0,
    "gflops": {"total": 3.0},
}


def grid_file(tmp_path: Path, top: str = "", rows: str = '[[rows]]\nname = "dense"\n') -> str:
    """A grid file of the micro recipe with one dense row (`top` before, `rows` replacing it)."""
    path = tmp_path / "grid.toml"
    path.write_text(
        f'{top}recipe = "{MICRO}"\nseeds = [0]\n[pretrain]\nrecipe = "{MICRO}"\n'
        f'[bench]\nrecipe = "{MICRO}"\n{rows}',
        encoding="utf-8",
    )
    return str(path)
