"""The grid file's semantics a researcher relies on: the order in which its layers of keys
apply, paths against the grid file, seeds crossed into stable run ids, shards, the reference
row, and what `--list` shows for each run."""

from __future__ import annotations

import os

import pytest
from grid_builders import HEADER, MICRO, write_grid

from sparsekit.errors import UserError
from sparsekit.grid.expand import load_grid
from sparsekit.grid.shard import shard_runs

RANDOM = '\n[[rows]]\nname = "r"\nstrategy = { name = "random", tkr = 0.5 }\n'


def test_each_layer_of_keys_goes_over_the_one_before(tmp_path):
    # The order the README states: the grid's recipe < the row's recipe < the grid's `set` <
    # the row's `strategy` < [finetune] < the row's `finetune` < the row's `set` < --set.
    # Each layer writes train.steps (or the warm-up) one higher than the one before, each row
    # stops at another layer, so a row's value names the last layer that reached it.
    base = write_grid(tmp_path, f'base = "{MICRO}"\n[train]\nsteps = 2\n', "row-recipe.toml")
    header = HEADER.replace("seeds = [0]", 'seeds = [0]\nset = ["train.steps=3"]')
    rows = f"""
[[rows]]
name = "grid-set"
strategy = {{ name = "random", tkr = 0.5 }}

[[rows]]
name = "row-recipe"
recipe = "{base.name}"
strategy = {{ name = "random", tkr = 0.3 }}

[[rows]]
name = "row-finetune"
strategy = {{ name = "random", tkr = 0.2 }}
finetune = {{ steps = 5 }}

[[rows]]
name = "row-set"
strategy = {{ name = "random", tkr = 0.1, warmup = "linear", warmup_steps = 6 }}
finetune = {{ steps = 5 }}
set = ["train.steps=6", "strategy.warmup_steps=7"]
"""
    grid = load_grid(write_grid(tmp_path, header + rows))
    steps = {r.row: r.recipe.train.steps for r in grid.runs}
    # The row's recipe (2) is under the grid's `set` (3) as the grid's recipe (1) is.
    assert steps == {"grid-set": 3, "row-recipe": 3, "row-finetune": 5, "row-set": 6}
    assert grid.runs[3].recipe.strategy.warmup_steps == 7  # its `set` over its `strategy`

    with_finetune = header + "\n[finetune]\nsteps = 4\n" + rows
    grid = load_grid(write_grid(tmp_path, with_finetune), ["train.steps=9"])
    assert {r.recipe.train.steps for r in grid.runs} == {9}  # --set over every row's keys
    grid = load_grid(write_grid(tmp_path, with_finetune))
    steps = {r.row: r.recipe.train.steps for r in grid.runs}
    assert steps == {"grid-set": 4, "row-recipe": 4, "row-finetune": 5, "row-set": 6}


def test_set_on_the_command_line_beats_a_row_warmup_and_the_finetune_steps(tmp_path, cli):
    rows = RANDOM.replace("tkr = 0.5 }", 'tkr = 0.5, warmup = "linear", warmup_steps = 5 }')
    rows += "finetune = { steps = 30 }\n"
    path = write_grid(tmp_path, HEADER + "\n[finetune]\nsteps = 8\n" + rows)
    grid = load_grid(path, ["train.steps=3", "strategy.warmup_steps=2"])
    assert (grid.runs[0].recipe.train.steps, grid.runs[0].recipe.strategy.warmup_steps) == (3, 2)
    # --list shows the values the run trains with, not the row's replaced ones (5 and 30).
    code, out, _ = cli("grid", str(path), "--list", "--set", "train.steps=3", "--set",
                       "strategy.warmup_steps=2")  # fmt: skip
    assert code == 0
    assert out.splitlines()[-1].split("  ")[-1] == (
        'strategy.name="random" strategy.tkr=0.5 strategy.warmup="linear" '
        "strategy.warmup_steps=2 train.steps=3"
    )
    assert grid.runs[0].overrides == (
        'strategy.name="random"',
        "strategy.tkr=0.5",
        'strategy.warmup="linear"',
        "strategy.warmup_steps=2",
        "train.steps=3",
    )


def test_a_key_the_row_writes_twice_is_listed_once_with_the_value_that_won(tmp_path):
    rows = RANDOM + 'finetune = { steps = 6 }\nset = ["train.steps=4", "train={lr=1e-3}"]\n'
    (run,) = load_grid(write_grid(tmp_path, HEADER + rows)).runs
    assert (run.recipe.train.steps, run.recipe.train.lr) == (4, 1e-3)
    assert run.overrides == (
        'strategy.name="random"',
        "strategy.tkr=0.5",
        "train.steps=4",
        "train.lr=0.001",
    )


def test_strategy_keys_of_set_reach_the_bench_recipe_the_row_is_timed_with(tmp_path):
    # The bench must time what the row trains: a --set ratio trained at 0.3 was timed at 0.5.
    grid = load_grid(write_grid(tmp_path, HEADER + RANDOM), ["strategy.tkr=0.3"])
    (run,) = grid.runs
    assert (run.recipe.strategy.tkr, run.bench.strategy.tkr) == (0.3, 0.3)
    assert run.dense_bench.strategy.name == "dense"
    rows = RANDOM + 'set = ["strategy.tkr=0.2"]\n'
    (run,) = load_grid(write_grid(tmp_path, HEADER + rows)).runs
    assert (run.recipe.strategy.tkr, run.bench.strategy.tkr) == (0.2, 0.2)
    # Keys of the other tables stay off the bench recipe (the micro bench's train.steps is 1).
    (run,) = load_grid(write_grid(tmp_path, HEADER + RANDOM), ["train.steps=5"]).runs
    assert (run.recipe.train.steps, run.bench.train.steps) == (5, 1)


def test_two_dense_rows_that_differ_only_in_keys_dense_ignores_are_one_run(tmp_path):
    # plugins/dense.py: dense takes tkr, sites and warm-up and ignores them.
    rows = """
[[rows]]
name = "dense"
strategy = { name = "dense" }

[[rows]]
name = "dense-b"
strategy = { name = "dense", tkr = 0.5, warmup = "linear", warmup_steps = 4 }
"""
    with pytest.raises(UserError, match=r"rows\[1\]: rows 'dense' and 'dense-b' resolve to the"):
        load_grid(write_grid(tmp_path, HEADER + rows))
    # A key that changes a dense run (its steps) keeps two dense rows apart.
    rows = rows.replace("warmup_steps = 4 }", "warmup_steps = 4 }\nfinetune = { steps = 2 }")
    assert len(load_grid(write_grid(tmp_path, HEADER + rows)).runs) == 2


def test_a_malformed_set_is_named_as_the_command_line(tmp_path, cli):
    path = write_grid(tmp_path, HEADER + RANDOM)
    code, out, err = cli("grid", str(path), "--list", "--set", "rows.r.strategy.tkr")
    assert code == 2
    assert out == ""
    assert err.strip().splitlines() == [
        "error: --set: 'rows.r.strategy.tkr' is not KEY=VALUE; write e.g. strategy.tkr=0.3"
    ]


def test_a_strategy_key_the_row_strategy_does_not_take_is_one_line_naming_the_row(tmp_path, cli):
    rows = RANDOM.replace("tkr = 0.5 }", 'tkr = 0.5, prune = "objects" }')
    code, out, err = cli("grid", str(write_grid(tmp_path, HEADER + rows)), "--list")
    assert (code, out) == (2, "")
    (line,) = err.strip().splitlines()
    assert "rows[0].strategy.prune: (row 'r'" in line
    assert "unknown key" in line and "warmup_steps" in line


def test_paths_are_the_grid_files_from_any_working_directory(tmp_path, monkeypatch):
    folder = tmp_path / "grids" / "g"
    write_grid(folder / "recipes", f'base = "{MICRO}"\n[train]\nsteps = 4\n', "row.toml")
    bench = f'base = "{MICRO}"\n[strategy]\nname = "random"\ntkr = 0.5\n'
    write_grid(folder / "recipes", bench, "bench.toml")
    (folder / "ckpt").mkdir()
    (folder / "ckpt" / "dense.pt").write_bytes(b"")
    header = HEADER.replace(
        f'[pretrain]\nrecipe = "{MICRO}"', '[pretrain]\ncheckpoint = "ckpt/dense.pt"'
    )
    rows = RANDOM + 'recipe = "recipes/row.toml"\nbench_recipe = "recipes/bench.toml"\n'
    write_grid(folder, header + rows)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    grid = load_grid(os.path.join("..", "grids", "g", "grid.toml"), out=tmp_path / "out")
    (run,) = grid.runs
    assert grid.pretrain_checkpoint == (folder / "ckpt" / "dense.pt").resolve()
    assert run.recipe.train.steps == 4  # the row's recipe, found next to the grid file
    assert run.recipe.train.init == str((folder / "ckpt" / "dense.pt").resolve())
    assert run.bench.strategy.name == "random"
    # From the grid's own folder (a --resume from there): the same run.
    monkeypatch.chdir(folder)
    (again,) = load_grid("grid.toml", out=tmp_path / "out").runs
    assert again.config_sha == run.config_sha


def test_run_ids_cross_rows_with_seeds_and_survive_reordering_and_appending(tmp_path):
    rows = [
        '\n[[rows]]\nname = "dense"\nstrategy = { name = "dense" }\n',
        RANDOM,
        '\n[[rows]]\nname = "r3"\nstrategy = { name = "random", tkr = 0.3 }\n',
    ]
    header = HEADER.replace("seeds = [0]", "seeds = [2, 0, 5]")
    grid = load_grid(write_grid(tmp_path, header + rows[0] + rows[1]))
    ids = [r.id for r in grid.runs]
    assert ids == ["dense-s2", "dense-s0", "dense-s5", "r-s2", "r-s0", "r-s5"]
    sha = {r.id: r.config_sha for r in grid.runs}
    assert len(set(sha.values())) == 6
    # Reordered, and a row appended: the finished runs keep their ids and configurations
    # (what --resume matches), so only the new row's runs are left to do.
    grid = load_grid(write_grid(tmp_path, header + rows[1] + rows[0] + rows[2]))
    again = {r.id: r.config_sha for r in grid.runs}
    assert {k: again[k] for k in sha} == sha
    assert sorted(set(again) - set(sha)) == ["r3-s0", "r3-s2", "r3-s5"]


def test_shards_partition_the_runs_and_an_appended_row_moves_none(tmp_path):
    rows = "".join(
        f'\n[[rows]]\nname = "r{k}"\nstrategy = {{ name = "random", tkr = 0.{k} }}\n'
        for k in range(1, 4)
    )
    header = HEADER.replace("seeds = [0]", "seeds = [0, 1]")
    runs = load_grid(write_grid(tmp_path, header + rows)).runs
    ids = [r.id for r in runs]
    for n in (1, 2, 4, 6):
        parts = [[r.id for r in shard_runs(runs, (i, n))] for i in range(n)]
        assert sorted(sum(parts, [])) == sorted(ids)  # union: all, each exactly once
        assert parts[0] == ids[::n]  # every N-th run from I, in row-major order
    more = rows + '\n[[rows]]\nname = "r9"\nstrategy = { name = "random", tkr = 0.9 }\n'
    longer = load_grid(write_grid(tmp_path, header + more)).runs
    for i in range(4):
        before = [r.id for r in shard_runs(runs, (i, 4))]
        after = [r.id for r in shard_runs(longer, (i, 4))]
        assert after[: len(before)] == before


@pytest.mark.parametrize(
    ("rows", "reference", "expected"),
    [
        # A dense row under another name is the reference; the first of two.
        ('"r", "base", "base2"', "", {"base"}),
        # No dense row: no reference (relative changes are left blank).
        ('"r"', "", set()),
        # `reference` names any row, sparse ones too.
        ('"r", "base"', 'reference = "r"', {"r"}),
    ],
)
def test_the_reference_row(tmp_path, rows, reference, expected):
    tables = {
        "r": RANDOM,
        "base": '\n[[rows]]\nname = "base"\nstrategy = { name = "dense" }\n',
        "base2": '\n[[rows]]\nname = "base2"\nstrategy = { name = "dense" }\n'
        + "finetune = { steps = 2 }\n",
    }
    text = HEADER.replace("seeds = [0]", f"seeds = [0, 1]\n{reference}")
    text += "".join(tables[name.strip('" ')] for name in rows.split(","))
    grid = load_grid(write_grid(tmp_path, text))
    assert {r.row for r in grid.runs if r.reference} == expected
    assert all(r.reference for r in grid.runs if r.row in expected)
