"""The grid file: expansion into runs, validation before any work, shards, `--list`."""

from __future__ import annotations

import dataclasses

import pytest
from grid_builders import HEADER, MICRO, ROWS, write_grid

from sparsekit.errors import UserError
from sparsekit.grid.expand import load_grid
from sparsekit.grid.rows import merge_strategy
from sparsekit.grid.shard import parse_shard, shard_runs


def test_rows_cross_seeds_into_run_ids_in_row_major_order(tmp_path):
    path = write_grid(tmp_path, HEADER.replace("seeds = [0]", "seeds = [0, 3]") + ROWS)
    grid = load_grid(path, out=tmp_path / "out")
    assert [r.id for r in grid.runs] == ["dense-s0", "dense-s3", "random-0.5-s0", "random-0.5-s3"]
    assert [(r.row, r.seed, r.recipe.seed) for r in grid.runs] == [
        ("dense", 0, 0),
        ("dense", 3, 3),
        ("random-0.5", 0, 0),
        ("random-0.5", 3, 3),
    ]
    assert [r.recipe.strategy.name for r in grid.runs] == ["dense", "dense", "random", "random"]
    assert grid.runs[2].recipe.strategy.tkr == 0.5
    assert [r.reference for r in grid.runs] == [True, True, False, False]
    init = (tmp_path / "out" / "pretrain" / "final.pt").resolve()
    assert {r.recipe.train.init for r in grid.runs} == {str(init)}


def test_row_finetune_keys_override_the_grid_finetune_table(tmp_path):
    rows = ROWS.replace("tkr = 0.5 }", "tkr = 0.5 }\nfinetune = { steps = 7 }")
    text = HEADER + "\n[finetune]\nsteps = 5\nlr = 1e-4\n" + rows
    grid = load_grid(write_grid(tmp_path, text))
    dense, random = (r.recipe.train for r in grid.runs)
    assert (dense.steps, dense.lr) == (5, 1e-4)
    assert (random.steps, random.lr) == (7, 1e-4)


def test_set_applies_to_every_run_and_to_the_pretraining(tmp_path):
    grid = load_grid(write_grid(tmp_path, HEADER + ROWS), ["train.batch_size=3"])
    assert {r.recipe.train.batch_size for r in grid.runs} == {3}
    assert grid.pretrain_recipe.train.batch_size == 3


def test_another_strategy_replaces_the_table_and_the_same_one_merges_into_it():
    data = {"strategy": {"name": "store3d", "tkr": 0.5, "buffer": "remove"}}
    assert merge_strategy(data, {"name": "random", "tkr": 0.3})["strategy"] == {
        "name": "random",
        "tkr": 0.3,
    }
    assert merge_strategy(data, {"tkr": 0.1})["strategy"] == {
        "name": "store3d",
        "tkr": 0.1,
        "buffer": "remove",
    }


def test_bench_recipe_takes_the_row_strategy_beside_a_dense_one(tmp_path):
    grid = load_grid(write_grid(tmp_path, HEADER + ROWS))
    run = grid.runs[1]
    assert (run.bench.strategy.name, run.bench.strategy.tkr) == ("random", 0.5)
    assert run.dense_bench.strategy.name == "dense"
    assert run.bench.name == "random-0.5"


def test_a_row_recipe_trains_its_strategy_and_its_own_keys_go_over_the_bench(tmp_path):
    (tmp_path / "store.toml").write_text(
        f'base = "{MICRO}"\n[strategy]\nname = "store3d"\ntkr = 0.3\n[strategy.tokens]\n'
        "layers = [0, 1]\n"
    )
    (tmp_path / "bench-store.toml").write_text(
        f'base = "{MICRO}"\n[strategy]\nname = "store3d"\ntkr = 0.3\n'
    )
    rows = (
        '[[rows]]\nname = "s"\nrecipe = "store.toml"\nbench_recipe = "bench-store.toml"\n'
        'strategy = { buffer = "remove" }\n'
    )
    run = load_grid(write_grid(tmp_path, HEADER + rows)).runs[0]
    assert (run.recipe.strategy.tkr, run.recipe.strategy.buffer) == (0.3, "remove")
    assert list(run.recipe.strategy.tokens.layers) == [0, 1]
    assert run.bench.strategy.buffer == "remove"
    assert list(run.bench.strategy.tokens.layers) == []  # the bench recipe's own sites


def test_a_bench_recipe_of_another_strategy_than_the_row_trains_is_refused(tmp_path):
    (tmp_path / "store.toml").write_text(f'base = "{MICRO}"\n[strategy]\nname = "store3d"\n')
    rows = '[[rows]]\nname = "s"\nrecipe = "store.toml"\n'
    with pytest.raises(UserError) as info:
        load_grid(write_grid(tmp_path, HEADER + rows))
    assert info.value.line().endswith(
        "rows[0]: (row 's') the bench recipe times 'dense' but the row trains 'store3d'; give "
        "the row a bench_recipe or strategy.name"
    )


def test_an_existing_checkpoint_is_used_relative_to_the_grid_file(tmp_path):
    (tmp_path / "ckpt").mkdir()
    (tmp_path / "ckpt" / "dense.pt").write_bytes(b"")
    text = HEADER.replace("[pretrain]\n", '[pretrain]\ncheckpoint = "ckpt/dense.pt"\n')
    grid = load_grid(write_grid(tmp_path, text + ROWS))
    assert grid.pretrain_checkpoint == (tmp_path / "ckpt" / "dense.pt").resolve()
    assert grid.pretrain_recipe is None
    assert grid.runs[0].recipe.train.init == str(grid.pretrain_checkpoint)


def test_config_sha_ignores_machine_local_paths_but_not_the_row(tmp_path):
    path = write_grid(tmp_path, HEADER + ROWS)
    a = load_grid(path, ['data.cache_dir="/x"'], out=tmp_path / "a")
    b = load_grid(path, ['data.cache_dir="/y"'], out=tmp_path / "b")
    assert [r.config_sha for r in a.runs] == [r.config_sha for r in b.runs]
    changed = write_grid(tmp_path, HEADER + ROWS.replace("0.5 }", "0.4 }"), "other.toml")
    assert load_grid(changed).runs[1].config_sha != a.runs[1].config_sha


def test_config_sha_names_a_bench_device_other_than_the_cpu(tmp_path):
    shas = {}
    for device in ("", 'device = "cpu"\n', 'device = "cuda"\n'):
        path = write_grid(tmp_path, HEADER + device + ROWS)
        shas[device] = [r.config_sha for r in load_grid(path).runs]
    # The CPU, written or not, keeps the hashes of grids from before the key (resumable).
    assert shas[""] == shas['device = "cpu"\n']
    assert all(a != b for a, b in zip(shas[""], shas['device = "cuda"\n'], strict=True))


def test_a_bench_device_the_machine_lacks_is_refused_before_any_training(
    tmp_path, cli, monkeypatch
):
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    path = write_grid(tmp_path, HEADER + 'device = "cuda"\n' + ROWS)
    code, _, err = cli("grid", str(path), "--out", str(tmp_path / "out"))
    assert code == 2
    assert err == f"error: {path}: bench.device: 'cuda': this machine has no CUDA device; use cpu\n"
    assert not (tmp_path / "out").exists()
    # Listing runs nothing, so a grid prepared for GPU machines lists anywhere.
    assert cli("grid", str(path), "--list")[0] == 0


def test_the_rows_are_timed_on_the_bench_device(tmp_path, monkeypatch):
    import sparsekit.bench.measure as measure_module
    from sparsekit.grid.runner import bench_run

    seen = []

    def measure(recipes, **kwargs):
        seen.append(kwargs["device"])
        row = {
            "latency_ms": {"total": 2.0},
            "gflops": {},
            **dict.fromkeys(("mkr", "query_keep", "buffer_bytes", "peak_mem_bytes"), 0),
            "repeats": 1,
            "threads": 1,
            "device": kwargs["device"],
        }
        return [row] * len(recipes)

    monkeypatch.setattr(measure_module, "measure", measure)
    grid = load_grid(write_grid(tmp_path, HEADER + 'device = "cuda:1"\n' + ROWS))
    assert bench_run(grid.runs[1], grid.spec.bench, progress=False)["device"] == "cuda:1"
    assert seen == ["cuda:1"]


BAD = [
    ('[[rows]]\nnmae = "a"\n', "rows[0].nmae: unknown key; did you mean 'name'?"),
    (
        '[[rows]]\nname = "a"\n[[rows]]\nname = "a"\n',
        "rows[1].name: duplicate row name 'a' (also rows[0])",
    ),
    ('[[rows]]\nname = "a b"\n', "rows[0].name: 'a b' is not a run-folder name"),
    (
        '[[rows]]\nname = "a"\nstrategy = { name = "random", tkkr = 0.5 }\n',
        "rows[0].strategy.tkkr: (row 'a', recipe micro.toml) unknown key; did you mean 'tkr'?",
    ),
    (
        '[[rows]]\nname = "a"\nstrategy = { name = "random", tkr = 1.5 }\n',
        "rows[0].strategy.tkr: (row 'a', recipe micro.toml) 1.5 is outside (0, 1]",
    ),
    (
        '[[rows]]\nname = "a"\nstrategy = { name = "store3d", buffer = "keep" }\n',
        "rows[0].strategy.buffer: (row 'a', recipe micro.toml) got a string 'keep'; "
        "expected one of 'store', 'remove'",
    ),
    (
        '[[rows]]\nname = "a"\nfinetune = { stepz = 3 }\n',
        "rows[0].finetune.stepz: unknown key; did you mean 'steps'?",
    ),
    (
        '[[rows]]\nname = "a"\nfinetune = { steps = "3" }\n',
        "rows[0].finetune.steps: got a string '3'; expected an integer",
    ),
    ('[[rows]]\nname = "a"\nrecipe = "nope.toml"\n', "rows[0].recipe: file 'nope.toml' not found"),
    (
        '[[rows]]\nname = "a"\nset = ["nosuch.key=1"]\n',
        "rows[0].set: 'nosuch.key=1': nosuch: (row 'a', recipe micro.toml) unknown key",
    ),
    (
        '[[rows]]\nname = "a"\nstrategy = { name = "random", queries = { ratios = [0.5, 0.4, '
        "0.3, 0.2, 0.1, 0.05] } }\n",
        "rows[0].strategy.queries.ratios: (row 'a') 6 values for the ",
    ),
    ("", "rows: no rows"),
]


@pytest.mark.parametrize(("rows", "expected"), BAD)
def test_a_bad_row_is_named_with_what_would_be_valid(tmp_path, rows, expected):
    with pytest.raises(UserError) as info:
        load_grid(write_grid(tmp_path, HEADER + rows))
    assert info.value.file == str(tmp_path / "grid.toml")
    assert expected in info.value.line()


BAD_TOP = [
    ("seeds = [0]", "seeds = [0, 0]", "seeds: [0, 0] repeats a seed"),
    ("seeds = [0]", 'seeds = "0"', "seeds: got a string '0'; expected an array of integers"),
    ('name = "t"', 'name = "t"\nreferense = "dense"', "referense: unknown key; did you mean"),
    ('name = "t"', 'name = "t"\nreference = "nope"', "reference: 'nope' is not a row"),
    ("repeats = 1", "repeats = 0", "bench.repeats: 0 is below 1"),
    ("repeats = 1", "repeats = 10001", "bench.repeats: 10001 rounds are too many; use at most"),
    ("warmup = 0", "warmup = 99999999", "bench.warmup: 99999999 rounds are too many"),
    ("warmup = 0", "warmup = 0\nseeds = [5]", "bench.seeds: [5] not in seeds [0]"),
    (
        "warmup = 0",
        'warmup = 0\ndevice = "gpu"',
        "bench.device: 'gpu' is no device; use cpu, cuda or cuda:N",
    ),
    (f'recipe = "{MICRO}"\nseeds', 'recipe = "missing.toml"\nseeds', "recipe: file 'missing"),
    (
        f'[pretrain]\nrecipe = "{MICRO}"',
        '[pretrain]\ncheckpoint = "none.pt"',
        "pretrain: checkpoint 'none.pt' not found; give pretrain.checkpoint",
    ),
]


@pytest.mark.parametrize(("old", "new", "expected"), BAD_TOP)
def test_a_bad_grid_key_is_named_with_what_would_be_valid(tmp_path, old, new, expected):
    assert old in HEADER
    with pytest.raises(UserError) as info:
        load_grid(write_grid(tmp_path, HEADER.replace(old, new) + ROWS))
    assert expected in info.value.line()


def test_shard_i_of_n_takes_every_nth_run_starting_at_i(tmp_path):
    grid = load_grid(write_grid(tmp_path, HEADER.replace("[0]", "[0, 1, 2]") + ROWS))
    ids = [r.id for r in grid.runs]
    shards = [[r.id for r in shard_runs(grid.runs, (i, 4))] for i in range(4)]
    assert shards == [ids[0::4], ids[1::4], ids[2::4], ids[3::4]]
    assert sorted(sum(shards, [])) == sorted(ids)


@pytest.mark.parametrize("text", ["4/4", "1", "a/b", "-1/2", "0/0"])
def test_a_shard_outside_0_to_n_is_a_user_error(text):
    with pytest.raises(UserError, match="is not I/N"):
        parse_shard(text)


def test_list_prints_each_run_with_its_row_seed_and_overrides(tmp_path, cli):
    path = write_grid(tmp_path, HEADER.replace("[0]", "[0, 1]") + ROWS)
    code, out, _ = cli("grid", str(path), "--list")
    assert code == 0
    assert out.splitlines() == [
        f"grid t: 4 runs (2 rows x 2 seeds); from pre-training {MICRO} into DIR/pretrain/",
        "run            row         seed  strategy tkr  overrides",
        'dense-s0       dense       0     dense 1       strategy.name="dense"',
        'dense-s1       dense       1     dense 1       strategy.name="dense"',
        'random-0.5-s0  random-0.5  0     random 0.5    strategy.name="random" strategy.tkr=0.5',
        'random-0.5-s1  random-0.5  1     random 0.5    strategy.name="random" strategy.tkr=0.5',
    ]


def test_list_of_a_shard_with_out_marks_finished_runs(tmp_path, cli):
    from grid_builders import record

    from sparsekit.grid.results import append_result

    path = write_grid(tmp_path, HEADER.replace("[0]", "[0, 1]") + ROWS)
    sha = next(r.config_sha for r in load_grid(path).runs if r.id == "random-0.5-s1")
    append_result(tmp_path / "out" / "results.jsonl", record("random-0.5", 1, sha=sha))
    code, out, _ = cli(
        "grid", str(path), "--list", "--shard", "1/2", "--out", str(tmp_path / "out")
    )
    assert code == 0
    assert out.splitlines()[0].startswith("grid t: shard 1/2, 2 of 4 runs (2 rows x 2 seeds); ")
    assert [line.split()[:6] for line in out.splitlines()[2:]] == [
        ["dense-s1", "dense", "1", "dense", "1", "todo"],
        ["random-0.5-s1", "random-0.5", "1", "random", "0.5", "done"],
    ]


def test_a_row_with_a_site_beyond_the_detector_fails_before_any_run(tmp_path, cli):
    rows = (
        ROWS
        + '\n[[rows]]\nname = "bad"\nstrategy = { name = "random", tokens = { layers = [9] } }\n'
    )
    path = write_grid(tmp_path, HEADER + rows)
    code, _, err = cli("grid", str(path), "--out", str(tmp_path / "out"))
    assert code == 2 and "strategy.tokens.layers" in err and "use 0 .. " in err
    assert not (tmp_path / "out").exists()


def test_a_fresh_grid_into_a_non_empty_folder_is_refused_naming_resume(tmp_path, cli):
    path = write_grid(tmp_path, HEADER + ROWS)
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "something").write_text("x")
    code, _, err = cli("grid", str(path), "--out", str(tmp_path / "out"))
    assert code == 2
    assert err.startswith(f"error: {tmp_path / 'out'}: ")
    assert "--resume" in err


def test_a_split_that_fills_no_stream_slot_is_refused_before_training(tmp_path):
    from sparsekit.grid.runner import check_enough_scenes

    run = load_grid(write_grid(tmp_path, HEADER + ROWS)).runs[0]  # 1 scene of 2 frames, batch 1
    whole = dataclasses.replace(
        run.recipe, data=dataclasses.replace(run.recipe.data, clip_frames=0)
    )
    check_enough_scenes(whole, nproc=1)
    with pytest.raises(
        UserError, match="1 train scenes of 2 frames, as scenes, fill none of the 2"
    ):
        check_enough_scenes(whole, nproc=2)
    # Cut into clips of one frame, the one scene fills both slots of two processes.
    clips = dataclasses.replace(
        run.recipe, data=dataclasses.replace(run.recipe.data, clip_frames=1)
    )
    check_enough_scenes(clips, nproc=2)
    with pytest.raises(UserError, match="as clips of 1 frames, fill none of the 3"):
        check_enough_scenes(clips, nproc=3)


def test_the_grids_readme_example_is_a_valid_grid():
    import re
    from pathlib import Path

    grids = Path(__file__).resolve().parents[2] / "recipes" / "grids"
    text = (grids / "README.md").read_text(encoding="utf-8")
    (example,) = re.findall(r"```toml\n(.*?)```", text, re.S)
    path = grids / ".readme-example.toml"
    path.write_text(example, encoding="utf-8")
    try:
        grid = load_grid(path)
    finally:
        path.unlink()
    assert [r.id for r in grid.runs] == [
        f"{row}-s{seed}" for row in ("dense", "store3d-0.5") for seed in (0, 1, 2)
    ]


def test_a_bad_value_is_blamed_on_the_set_that_wrote_it(tmp_path):
    """As `sparsekit check` names a `--set`: the grid's `set`, a row's `set` (BAD above) or the
    command line, whichever wrote the key last, not the first row of the grid file. The
    pre-training recipe, checked first, takes the grid's `set` and `--set` too."""
    path = write_grid(
        tmp_path, HEADER.replace('name = "t"', 'name = "t"\nset = ["train.lr=-1"]') + ROWS
    )
    with pytest.raises(UserError) as info:
        load_grid(path)
    assert info.value.line() == (
        f"{path}: set: 'train.lr=-1': train.lr: (recipe micro.toml) -1.0 is not "
        "positive; use e.g. 4e-4"
    )
    with pytest.raises(UserError) as info:
        load_grid(write_grid(tmp_path, HEADER + ROWS), ["strategy.tkr=1.5"])
    assert info.value.line() == (
        f"{tmp_path / 'grid.toml'} (--set strategy.tkr=1.5): strategy.tkr: (recipe micro.toml) "
        "1.5 is outside (0, 1]; use a ratio such as 0.5"
    )
    # A row's own strategy table over the grid's `set`: the row is named, not the `set`.
    rows = ROWS.replace("tkr = 0.5", "tkr = 2.0")
    text = HEADER.replace('name = "t"', 'name = "t"\nset = ["strategy.tkr=0.5"]') + rows
    with pytest.raises(UserError) as info:
        load_grid(write_grid(tmp_path, text))
    assert info.value.line().startswith(f"{tmp_path / 'grid.toml'}: rows[1].strategy.tkr: ")


def test_finished_runs_are_tabulated_where_the_grid_file_now_puts_their_rows(tmp_path):
    from grid_builders import record

    from sparsekit.grid.runner import of_this_grid

    # ROWS, its two rows swapped and the dense one noted.
    rows = """
[[rows]]
name = "random-0.5"
strategy = { name = "random", tkr = 0.5 }

[[rows]]
name = "dense"
note = "now noted"
strategy = { name = "dense" }
"""
    text = HEADER.replace('name = "t"', 'name = "t"\nreference = "dense"')
    grid = load_grid(write_grid(tmp_path, text + rows))
    # As the runs finished under the old file: dense first, no note, random-0.5 second.
    old = [
        record("dense", 0, row_index=0, reference=True),
        record("random-0.5", 0, row_index=1, strategy={"name": "random", "tkr": 0.5}),
    ]
    now = of_this_grid(old, grid, tmp_path / "results.jsonl")
    assert [(r["run"], r["row_index"], r["reference"], r["note"]) for r in now] == [
        ("dense-s0", 1, True, "now noted"),
        ("random-0.5-s0", 0, False, ""),
    ]
    assert old[0]["row_index"] == 0  # the records read are not changed in place
