"""Malformed input on the command line, second audit: every case exits with 2 and prints one
`error:` line naming the file or option, the field, the bad value and what is valid, before any
work starts, and nothing already written is lost."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest
from malformed import (
    BENCH,
    MICRO,
    OUT_COMMANDS,
    RECORD,
    ROOT,
    TINY,
    one_error_line,
    recipe,
    train_micro,
    usage_error,
)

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


def test_an_unknown_option_points_to_the_command_s_own_help(capsys, tmp_path):
    line = usage_error(capsys, "check", recipe(tmp_path), "--bogus", "1")
    assert line == "error: unrecognized arguments: --bogus 1; see `sparsekit check --help`"


# --- grids ----------------------------------------------------------------------------------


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


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"strategy": {"name": 3}}, "line 1: strategy.name is 3; a run record has a string"),
        ({"strategy": {"tkr": "x"}}, "line 1: strategy.tkr is 'x'; a run record has a number"),
        ({"note": ["a"]}, "line 1: note is ['a']; a run record has a string"),
        ({"reference": "yes"}, "line 1: reference is 'yes'; a run record has true or false"),
        ({"seconds": 5}, "line 1: seconds is 5; a run record has an object"),
        ({"bench": {"speedup": 1.0}}, "line 1: bench.latency_ms.total is missing"),
        ({"bench": BENCH | {"latency_ms": "x"}}, "line 1: bench.latency_ms is 'x'"),
        ({"bench": BENCH | {"speedup": "fast"}}, "line 1: bench.speedup is 'fast'"),
        ({"bench": BENCH | {"gflops": {"total": None}}}, "line 1: bench.gflops.total is None"),
    ],
)
def test_merging_a_record_the_tables_cannot_read_keeps_the_merged_output(
    cli, tmp_path, change, message
):
    import json

    shard, out = tmp_path / "shard", tmp_path / "out"
    shard.mkdir()
    out.mkdir()
    (shard / "results.jsonl").write_text(json.dumps(RECORD | change) + "\n")
    before = json.dumps(RECORD | {"run": "old-s0", "row": "old"}) + "\n"
    (out / "results.jsonl").write_text(before)
    code, _, err = cli("grid", "--merge", str(shard), "--out", str(out))
    line = one_error_line(err)
    assert code == 2 and "shard/results.jsonl: " in line and message in line
    assert (out / "results.jsonl").read_text() == before
    assert sorted(p.name for p in out.iterdir()) == ["results.jsonl"]


def test_a_timed_record_without_accuracy_still_plots(cli, tmp_path):
    import json

    shard = tmp_path / "shard"
    shard.mkdir()
    records = [RECORD | {"bench": BENCH}, RECORD | {"run": "r-s0", "row": "r", "bench": BENCH}]
    records[1] |= {"strategy": {"name": "random", "tkr": 0.5}, "metrics": {"NDS": 0.25}}
    (shard / "results.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    code, _, _ = cli("grid", "--merge", str(shard), "--out", str(tmp_path / "out"))
    assert code == 0 and (tmp_path / "out" / "frontier.png").is_file()


# --- bench ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["--repeats", "0"], "error: --repeats: 0 is below 1; use 1 or more"),
        (["--warmup", "-1"], "error: --warmup: -1 is negative; use 0 or more"),
        (["--threads", "100000000000"], "error: --threads: 100000000000 is outside [0, 1024]"),
        (["--plot", "s.png"], "error: --plot: is drawn only with --sweep"),
        (["--sweep", "tokens", "--plot", "s.pt"], "error: --plot: 's.pt' is not a picture file"),
    ],
)
def test_a_bad_bench_option_is_named_before_any_timing(cli, tmp_path, args, expected):
    code, _, err = cli("bench", recipe(tmp_path), *args)
    line = one_error_line(err)
    assert code == 2 and line.startswith(expected), line


def test_a_sweep_plot_that_is_a_folder_is_refused_before_timing(cli, tmp_path):
    (tmp_path / "s.png").mkdir()
    code, _, err = cli(
        "bench", recipe(tmp_path), "--sweep", "tokens", "--plot", str(tmp_path / "s.png")
    )
    assert code == 2 and "s.png: is a folder; give a file" in one_error_line(err)


# --- output folders and option values of eval, relevance, viz -------------------------------


@pytest.mark.parametrize(
    "args",
    [
        ["eval", "{recipe}", "--checkpoint", "c.pt", "--out", "{out}"],
        ["relevance", "{recipe}", "--out", "{out}"],
        ["viz", "run", "--sample", "0", "--out", "{out}"],
    ],
)
def test_an_out_that_is_a_file_is_refused_before_any_work(cli, tmp_path, args):
    out = tmp_path / "out"
    out.write_text("not a folder")
    path = recipe(tmp_path)
    code, _, err = cli(*[a.replace("{recipe}", path).replace("{out}", str(out)) for a in args])
    assert code == 2 and "out: exists and is not a folder" in one_error_line(err)
    assert out.read_text() == "not a folder"


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["--percentile", "200"], "error: --percentile: 200.0 is not a percentile; use one in"),
        (["--margin", "-1"], "error: --margin: -1.0 is not a margin; use a finite number"),
    ],
)
def test_relevance_names_the_option_that_is_wrong(cli, tmp_path, args, expected):
    code, _, err = cli("relevance", recipe(tmp_path), "--out", str(tmp_path / "o"), *args)
    assert code == 2 and one_error_line(err).startswith(expected)
    assert not (tmp_path / "o").exists()


# --- data -----------------------------------------------------------------------------------


@pytest.mark.parametrize("version", ["../escaped", "", ".", "a/b", "v1.0 mini"])
def test_export_refuses_a_version_that_is_not_one_folder_name(cli, tmp_path, version):
    out = tmp_path / "work" / "ds"
    code, _, err = cli("data", "export", recipe(tmp_path), "--out", str(out), "--version", version)
    line = one_error_line(err)
    assert code == 2 and f"--version: {version!r} is not a table folder name" in line
    assert not (tmp_path / "work").exists()


@pytest.mark.parametrize(("option", "value"), [("--out", "ds"), ("--version", "v1.0-trainval")])
def test_prepare_refuses_the_options_of_export(cli, tmp_path, option, value):
    code, _, err = cli("data", "prepare", recipe(tmp_path), option, value)
    assert code == 2 and one_error_line(err).startswith(f"error: {option}: belongs to export")


# --- check-plugin ---------------------------------------------------------------------------


@pytest.mark.parametrize(("name", "hint"), [("radnom", "(did you mean 'random'?)"), ("", "")])
def test_check_plugin_names_the_argument_and_the_registered_strategies(cli, name, hint):
    code, _, err = cli("check-plugin", name)
    line = one_error_line(err)
    assert code == 2 and line.startswith(f"error: NAME: unknown strategy {name!r}")
    assert hint in line and "; registered: " in line and "random" in line


# --- --set ----------------------------------------------------------------------------------


@pytest.mark.parametrize("text", ["train.steps=", "name= "])
def test_a_set_without_a_value_is_refused(cli, tmp_path, text):
    code, _, err = cli("check", recipe(tmp_path), "--set", text)
    key = text.partition("=")[0]
    line = one_error_line(err)
    assert code == 2 and line == (
        f"error: --set: {text!r} has no value; write {key}=VALUE ({key}='' for an empty string)"
    )


def test_an_empty_string_is_still_settable_in_quotes(cli, tmp_path):
    code, out, _ = cli("check", recipe(tmp_path), "--set", "train.init=''")
    assert code == 0 and 'init = ""' in out


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("train.steps", "--set: 'train.steps' is not KEY=VALUE"),
        ("train..steps=2", "--set: 'train..steps=2' is not KEY=VALUE"),
        (
            "train.stpes=2",
            "r.toml (--set train.stpes=2): train.stpes: unknown key; did you mean 'steps'?",
        ),
        (
            "train.steps=abc",
            "r.toml (--set train.steps=abc): train.steps: got a string 'abc'; expected an integer",
        ),
        ("train.steps.x=1", "--set: train.steps.x: train.steps is not a table"),
    ],
)
def test_a_malformed_set_is_named(cli, tmp_path, text, expected):
    code, _, err = cli("check", recipe(tmp_path), "--set", text)
    assert code == 2 and expected in one_error_line(err)


def test_only_a_value_the_command_line_set_is_blamed_on_its_set(cli, tmp_path):
    """The file's own mistake names the file alone; a `--set` that wrote the bad key (or the
    array holding it) is named beside the file, the last of several that wrote it."""
    path = recipe(tmp_path, '[train]\nsteps = "x"\n')
    code, _, err = cli("check", path, "--set", "train.lr=1e-3")
    assert code == 2 and one_error_line(err).startswith(f"error: {path}: train.steps: got a ")
    path = recipe(tmp_path, '[strategy]\nname = "random"\n')
    sets = ["--set", "strategy.tokens.ratios=[0.5]", "--set", 'strategy.tokens.ratios=[0.5, "x"]']
    code, _, err = cli("check", path, *sets)
    assert code == 2 and one_error_line(err).startswith(
        f'error: {path} (--set strategy.tokens.ratios=[0.5, "x"]): strategy.tokens.ratios[1]: '
    )


def test_a_grid_row_set_without_a_value_is_named_with_its_row(cli, tmp_path):
    path = grid_file(tmp_path, '[[rows]]\nname = "dense"\nset = ["train.steps="]\n')
    code, _, err = cli("grid", path, "--list")
    line = one_error_line(err)
    assert code == 2 and "grid.toml: rows[0]: (row 'dense', recipe micro.toml)" in line
    assert "'train.steps=' has no value" in line


# --- recipe files ---------------------------------------------------------------------------


@pytest.mark.parametrize("text", ["", "# only a comment\n\n"])
@pytest.mark.parametrize("as_base", [False, True])
def test_an_empty_recipe_file_is_refused(cli, tmp_path, text, as_base):
    empty = tmp_path / "empty.toml"
    empty.write_text(text)
    path = empty
    if as_base:
        path = tmp_path / "child.toml"
        path.write_text('base = "empty.toml"\nseed = 1\n')
    code, _, err = cli("check", str(path))
    line = one_error_line(err)
    assert code == 2 and line.startswith(f"error: {empty}: holds no keys; a recipe names")


@pytest.mark.parametrize(
    ("content", "expected"),
    [
        (b"\x00\x01\xff\xfe", "cannot read (UnicodeDecodeError); give a UTF-8 TOML file"),
        (b"a = \x00\n", "TOML syntax error: Invalid value (at line 1, column 5)"),
        (b"[model\n", "TOML syntax error: Expected ']'"),
    ],
)
def test_a_recipe_that_is_not_toml_is_named(cli, tmp_path, content, expected):
    path = tmp_path / "r.toml"
    path.write_bytes(content)
    code, _, err = cli("check", str(path))
    assert code == 2 and one_error_line(err).startswith(f"error: {path}: {expected}")


def test_a_recipe_that_is_a_folder_is_named(cli, tmp_path):
    (tmp_path / "r.toml").mkdir()
    code, _, err = cli("check", str(tmp_path / "r.toml"))
    assert code == 2 and "r.toml: cannot read (IsADirectoryError)" in one_error_line(err)


def test_an_unreadable_recipe_is_named(cli, tmp_path, monkeypatch):
    path = Path(recipe(tmp_path))

    def refuse(self: Path, *args, **kwargs) -> str:
        raise PermissionError(13, "Permission denied", str(self))

    monkeypatch.setattr(Path, "read_text", refuse)  # root reads a chmod 000 file anyway
    code, _, err = cli("check", str(path))
    assert code == 2 and f"{path}: cannot read (PermissionError)" in one_error_line(err)


@pytest.mark.parametrize("name", ['""', '"  "'])
def test_an_empty_run_name_is_refused(cli, tmp_path, name):
    code, _, err = cli("check", recipe(tmp_path, f"name = {name}\n"))
    assert code == 2 and "r.toml: name: " in one_error_line(err) and "is empty; give the run" in err


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("strategy = 3\n", "strategy: got 3; expected a table"),
        ('model = "tiny"\n', "model: expected a table, got a string 'tiny'"),
        ("[model]\nvit = 5\n", "model.vit: expected a table, got int 5"),
        (
            '[model.vit]\ndepth = "six"\n',
            "model.vit.depth: got a string 'six'; expected an integer",
        ),
        ("[train]\nsteps = 2.5\n", "train.steps: got float 2.5; expected an integer"),
        ("[data]\naugment = true\n", "data.augment: expected a table, got a boolean True"),
        ('[data.augment]\nscale = ["a", "b"]\n', "data.augment.scale[0]: got a string 'a'"),
        (
            '[strategy]\nname = "random"\n[strategy.tokens]\nlayers = [2.5]\n',
            "strategy.tokens.layers[0]: got float 2.5; expected an integer",
        ),
        ("seed = true\n", "seed: got True; expected an integer"),
        ("[model]\npreset = 1\n", "model.preset: unknown preset 1; valid presets: tiny"),
    ],
)
def test_a_wrong_typed_value_at_any_level_is_named(cli, tmp_path, text, expected):
    code, _, err = cli("check", recipe(tmp_path, text))
    assert code == 2 and f"r.toml: {expected}" in one_error_line(err)


# --- checkpoints ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    """A one-step micro run folder (final.pt, last.pt, recipe.toml, metrics.jsonl)."""
    return train_micro(tmp_path_factory.mktemp("trained"))


def resumable(trained: Path, tmp_path: Path, change=None) -> Path:
    """A copy of the trained run whose last.pt went through `change(state)`."""
    import torch

    run = tmp_path / "run"
    shutil.copytree(trained, run)
    if change is not None:
        state = torch.load(run / "last.pt", weights_only=True)
        change(state)
        torch.save(state, run / "last.pt")
    return run


def cache_of(trained: Path) -> list[str]:
    return ["--set", f"data.cache_dir={trained.parent / 'cache'}"]


def test_resuming_with_another_architecture_names_the_checkpoint(cli, tmp_path, trained):
    run = resumable(trained, tmp_path)
    # Without the run's recipe.toml, which names the changed key first
    # (tests/train/test_resume_recipe_guard.py); the checkpoint must still say why it does not fit.
    (run / "recipe.toml").unlink()
    before = {p.name: p.read_bytes() for p in run.iterdir()}
    args = ["--set", "model.decoder.num_init_queries=30", *cache_of(trained)]
    code, _, err = cli("train", str(MICRO), "--out", str(run), "--resume", *args)
    line = one_error_line(err)
    assert code == 2 and line.startswith(f"error: {run / 'last.pt'}: checkpoint does not fit")
    assert "anchors: checkpoint [20, 3], model [30, 3]" in line
    assert {p.name: p.read_bytes() for p in run.iterdir()} == before


@pytest.mark.parametrize(
    ("key", "value", "detail"),
    [
        ("position", "step 1", "TypeError"),
        ("rng", "x", "TypeError"),
        ("memory", {}, "KeyError"),
        ("optimizer", {"state": {}, "param_groups": []}, "ValueError"),
    ],
)
def test_resuming_a_spoilt_training_state_is_named(cli, tmp_path, trained, key, value, detail):
    run = resumable(trained, tmp_path, lambda state: state.__setitem__(key, value))
    before = {p.name: p.read_bytes() for p in run.iterdir()}
    code, _, err = cli("train", str(MICRO), "--out", str(run), "--resume", *cache_of(trained))
    line = one_error_line(err)
    assert code == 2 and line.startswith(
        f"error: {run / 'last.pt'}: holds a training state this run cannot continue ({detail}: "
    )
    assert "give a new --out" in line
    assert {p.name: p.read_bytes() for p in run.iterdir()} == before


# --- values that only failed when the detector was built or run -----------------------------


@pytest.mark.parametrize("value", ["0", "-1", "31"])
def test_a_pyramid_width_the_decoder_heads_cannot_split_is_refused(cli, tmp_path, value):
    code, _, err = cli("check", recipe(tmp_path), "--set", f"model.fpn_dim={value}")
    line = one_error_line(err)
    setter = f"r.toml (--set model.fpn_dim={value}): "
    assert code == 2 and f"{setter}model.fpn_dim: {value} is not a positive multiple of " in line
    assert "decoder.heads 4" in line


@pytest.mark.parametrize("views", ["1", "12"])
def test_a_camera_count_other_than_the_rigs_is_refused_before_training(cli, tmp_path, views):
    out = tmp_path / "run"
    code, _, err = cli(
        "train", recipe(tmp_path), "--out", str(out), "--set", f"model.views={views}"
    )
    line = one_error_line(err)
    setter = f"r.toml (--set model.views={views}): "
    assert code == 2 and f"{setter}model.views: {views} differs from the 6 cameras" in line
    assert line.endswith("use 6") and not out.exists()


@pytest.mark.parametrize(
    ("override", "expected"),
    [
        ("data.augment.scale=[2.0, 1.0]", "data.augment.scale: [2.0, 1.0]; use [lo, hi] with"),
        ("data.augment.shift=0.9", "data.augment.shift: 0.9; use a fraction in [0, 0.5]"),
        ("data.augment.flip=2", "data.augment.flip: 2.0; use a probability in [0, 1]"),
    ],
)
def test_an_augmentation_value_is_named_once(cli, tmp_path, override, expected):
    code, _, err = cli("check", recipe(tmp_path), "--set", override)
    assert code == 2 and f"r.toml (--set {override}): {expected}" in one_error_line(err)


def test_dynamicvit_ratios_that_miss_its_default_sites_are_named(cli, tmp_path):
    text = '[strategy]\nname = "dynamicvit"\ntkr = 0.5\n[strategy.tokens]\nratios = [0.5, 0.4]\n'
    out = tmp_path / "run"
    code, _, err = cli("train", recipe(tmp_path, text), "--out", str(out))
    line = one_error_line(err)
    assert (
        code == 2 and "r.toml: strategy.tokens.ratios: 2 values for the 3 sites [1, 3, 4]" in line
    )
    assert "(the default sites of a 6-block backbone); give one per site" in line
    assert not (out / "last.pt").exists()


@pytest.mark.parametrize(
    ("strategy", "stream", "expected"),
    [
        ("random", "tokens", "tokens.ratios: 2 values for the 1 sites [2] (the default sites of 6"),
        ("store3d", "queries", "queries.ratios: 2 values for the 1 sites [1] (the default sites"),
    ],
)
def test_ratios_that_miss_the_default_sites_are_named(cli, tmp_path, strategy, stream, expected):
    text = f'[strategy]\nname = "{strategy}"\ntkr = 0.5\n[strategy.{stream}]\nratios = [0.5, 0.4]\n'
    code, _, err = cli("bench", recipe(tmp_path, text), "--repeats", "1", "--warmup", "0")
    line = one_error_line(err)
    assert code == 2 and f"r.toml: strategy.{expected}" in line and "give one per site" in line


def test_a_viz_scale_beyond_any_page_is_refused_before_the_run_is_loaded(cli, tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "recipe.toml").write_text(f'base = "{TINY}"\n')
    (run / "final.pt").write_bytes(b"never read")
    code, _, err = cli(
        "viz", str(run), "--sample", "0", "--out", str(tmp_path / "v"), "--scale", "1000"
    )
    line = one_error_line(err)
    assert code == 2 and line == (
        "error: --scale: 1000 makes the 352-pixel views 352000 pixels wide; use 0 (automatic) "
        "or at most 11"
    )
    assert not (tmp_path / "v").exists()


@pytest.mark.parametrize("content", [b"", b"PK\x03\x04 truncated", b"not a checkpoint"])
def test_a_pretrained_checkpoint_that_is_no_checkpoint_fails_before_out_is_touched(
    cli, tmp_path, content
):
    (tmp_path / "dense.pt").write_bytes(content)
    path = Path(grid_file(tmp_path))
    path.write_text(
        path.read_text().replace(
            f'[pretrain]\nrecipe = "{MICRO}"', '[pretrain]\ncheckpoint = "dense.pt"'
        )
    )
    out = tmp_path / "out"
    code, _, err = cli("grid", str(path), "--out", str(out), "--quiet")
    line = one_error_line(err)
    assert code == 2 and line.startswith(f"error: {tmp_path / 'dense.pt'}: cannot read checkpoint")
    assert not out.exists()


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda p: p.mkdir(), "is a folder, not a checkpoint; give a .pt file"),
        (lambda p: None, "checkpoint not found; give the path of a .pt file"),
        (lambda p: p.write_bytes(b""), "cannot read checkpoint (EOFError)"),
        (lambda p: p.write_text("hello"), "cannot read checkpoint ("),
        # Reading a named pipe would wait for a writer for ever (audit 6).
        (
            os.mkfifo,
            "is a named pipe (FIFO) or a process substitution, not a file; give the "
            "path of a .pt file",
        ),
    ],
)
@pytest.mark.parametrize("command", ["eval", "bench", "train"])
def test_a_checkpoint_that_is_not_one_is_named_by_every_command(
    cli, tmp_path, make, message, command
):
    ckpt = tmp_path / "c.pt"
    make(ckpt)
    path = recipe(tmp_path)
    out = tmp_path / "out"
    args = {
        "eval": ["eval", path, "--checkpoint", str(ckpt), "--out", str(out)],
        "bench": ["bench", path, "--checkpoint", str(ckpt)],
        "train": ["train", path, "--out", str(out), "--set", f"train.init={ckpt}"],
    }[command]
    code, _, err = cli(*args)
    assert code == 2 and one_error_line(err).startswith(f"error: {ckpt}: {message}")
    assert not out.exists()
    assert not (out / "eval.json").exists() and not (out / "last.pt").exists()


def test_a_checkpoint_of_another_architecture_is_named_with_the_first_difference(cli, tmp_path):
    code, _, err = cli(
        "eval", str(MICRO), "--checkpoint", str(ROOT / "checkpoints" / "tiny-dense.pt"),
        "--out", str(tmp_path / "out"),
    )  # fmt: skip
    line = one_error_line(err)
    assert code == 2 and "tiny-dense.pt: anchors: checkpoint shape [200, 3] differs" in line
    assert "use a checkpoint of the same [model] table" in line
    assert not (tmp_path / "out").exists()


def test_a_base_that_is_a_folder_is_named_as_one(cli, tmp_path):
    (tmp_path / "base.toml").mkdir()
    path = tmp_path / "r.toml"
    path.write_text('base = "base.toml"\n')
    code, _, err = cli("check", str(path))
    line = one_error_line(err)
    assert code == 2 and f"{path}: base: base file 'base.toml' is a folder (looked at " in line


def test_a_grid_recipe_that_is_a_folder_is_named_as_one(cli, tmp_path):
    (tmp_path / "row.toml").mkdir()
    code, _, err = cli(
        "grid", grid_file(tmp_path, '[[rows]]\nname = "a"\nrecipe = "row.toml"\n'), "--list"
    )
    assert code == 2 and "rows[0].recipe: file 'row.toml' is a folder" in one_error_line(err)


@pytest.mark.parametrize("command", [["data", "prepare"], ["relevance"]])
def test_a_nuscenes_root_without_its_tables_names_the_recipe_keys(cli, tmp_path, command):
    nuscenes = ["--set", "data.source=nuscenes", "--set", f"data.nuscenes_root={tmp_path}"]
    extra = ["--out", str(tmp_path / "out")] if command == ["relevance"] else []
    code, _, err = cli(*command, recipe(tmp_path), *nuscenes, *extra)
    line = one_error_line(err)
    assert code == 2 and line.startswith(f"error: {tmp_path / 'v1.0-mini'}: no such nuScenes")
    assert "set data.nuscenes_root to the folder that holds samples/ and v1.0-mini/" in line
    assert "data.nuscenes_version" in line and not (tmp_path / "out").exists()


@pytest.mark.parametrize("below", [False, True])
@pytest.mark.parametrize("by_env", [False, True])
def test_a_scene_cache_that_is_a_file_is_named_before_any_scene(
    cli, tmp_path, monkeypatch, below, by_env
):
    blocker = tmp_path / "cache"
    blocker.write_text("a file")
    root = blocker / "sub" if below else blocker
    if by_env:
        monkeypatch.setenv("SPARSEKIT_CACHE", str(root))
        args = []
    else:
        args = ["--set", f"data.cache_dir={root}"]
    code, _, err = cli("data", "prepare", str(MICRO), *args)
    key = "$SPARSEKIT_CACHE" if by_env else "data.cache_dir"
    line = one_error_line(err)
    assert code == 2 and line.startswith(f"error: {root}: {key}: cannot hold the scene cache (")
    assert line.endswith("set data.cache_dir (or $SPARSEKIT_CACHE) to a folder you can write")
    assert blocker.read_text() == "a file"


@pytest.mark.parametrize(
    "args",
    [
        *OUT_COMMANDS,
        ["bench", "{recipe}", "--sweep", "tokens", "--plot", "{out}/s.png"],
    ],
)
def test_an_out_below_a_file_is_refused_before_any_work(cli, tmp_path, args):
    import json

    blocker = tmp_path / "file"
    blocker.write_text("a file")
    shard = tmp_path / "shard"
    shard.mkdir()
    (shard / "results.jsonl").write_text(json.dumps(RECORD) + "\n")
    values = {"{recipe}": recipe(tmp_path), "{grid}": grid_file(tmp_path), "{shard}": str(shard)}
    values["{out}"] = str(blocker / "out")
    for key, value in values.items():
        args = [a.replace(key, value) for a in args]
    code, _, err = cli(*args)
    line = one_error_line(err)
    assert code == 2 and f"lies below {blocker}, which is a file; give " in line
    assert blocker.read_text() == "a file"


@pytest.mark.parametrize("order", ["stream", "shuffle"])
def test_a_batch_larger_than_the_train_split_is_named_before_the_first_step(cli, tmp_path, order):
    out = tmp_path / "run"
    cache = f"data.cache_dir={tmp_path / 'cache'}"
    sets = ["--set", "train.batch_size=4", "--set", f"data.order={order}", "--set", cache]
    code, _, err = cli("train", str(MICRO), "--out", str(out), *sets)
    line = one_error_line(err)
    assert code == 2 and line == (
        f"error: {MICRO}: data.train_scenes: an epoch of the train split holds no full batch; "
        "give data.train_scenes at least train.batch_size x processes (4 x 1) scenes"
    )
    assert not out.exists()  # the data refused the recipe before the run folder was made


def test_a_dataset_too_small_for_a_batch_names_its_split_key():
    """On nuScenes the train split is sized by the scenes `data.train_split` names, not by
    the synthetic world's `data.train_scenes`."""
    import dataclasses

    from sparsekit.recipe import load_recipe
    from sparsekit.train.data import no_full_batch

    synthetic = load_recipe(MICRO)
    on_disk = dataclasses.replace(
        synthetic, data=dataclasses.replace(synthetic.data, source="nuscenes")
    )
    assert no_full_batch(synthetic, 2).key == "data.train_scenes"
    err = no_full_batch(on_disk, 2)
    assert err.key == "data.train_split" and err.message.startswith(
        "an epoch of the train split holds no full batch; give data.train_split at least "
    )


def micro_weights(tmp_path: Path, name: str, *sets: str) -> Path:
    """The state dict of a freshly built micro detector with `sets` applied, saved."""
    import torch

    from sparsekit.recipe import load_recipe
    from sparsekit.train.build import build_detector

    path = tmp_path / f"{name}.pt"
    torch.save(build_detector(load_recipe(MICRO, list(sets))).state_dict(), path)
    return path


STORE3D = ["strategy.name=store3d", "strategy.tkr=0.5"]


@pytest.mark.parametrize("command", ["eval", "viz"])
def test_a_checkpoint_of_another_configuration_of_the_strategy_is_refused(cli, tmp_path, command):
    ckpt = micro_weights(tmp_path, "det", *STORE3D)  # variant det: no ego-motion embedding
    sets = [a for s in [*STORE3D, "strategy.variant=plan"] for a in ("--set", s)]
    out = tmp_path / "out"
    if command == "eval":
        args = ["eval", str(MICRO), "--checkpoint", str(ckpt), "--out", str(out), *sets]
    else:
        from sparsekit.recipe import load_recipe

        run = tmp_path / "run"
        run.mkdir()
        load_recipe(MICRO, [*STORE3D, "strategy.variant=plan"]).write(run / "recipe.toml")
        shutil.copy(ckpt, run / "final.pt")
        ckpt = run / "final.pt"
        args = ["viz", str(run), "--sample", "0", "--out", str(out)]
    code, _, err = cli(*args)
    line = one_error_line(err)
    assert code == 2 and line.startswith(f"error: {ckpt}: strategy.")
    assert "lacks 12 of the 24 weights of the recipe's 'store3d' strategy" in line
    assert "use the recipe it was trained with" in line and not out.exists()


def test_another_detectors_dense_checkpoint_under_a_learned_strategy_is_one_error_line(
    tmp_path, cli
):
    """Before, the warning that it holds no strategy weights came first: two lines, the one
    that matters second."""
    wide = micro_weights(tmp_path, "wide", "model.vit.dim=64")
    import warnings

    sets = [a for s in STORE3D for a in ("--set", s)]
    with warnings.catch_warnings(record=True) as said:
        warnings.simplefilter("always")
        code, _, err = cli(
            "eval", str(MICRO), *sets, "--checkpoint", str(wide), "--out", str(tmp_path / "e")
        )
    assert [str(w.message) for w in said] == []
    line = one_error_line(err)
    assert code == 2 and line.startswith(f"error: {wide}: ")
    assert "differs from the model's" in line


def test_a_dense_checkpoint_under_a_learned_strategy_is_a_warning(tmp_path):
    from sparsekit.recipe import load_recipe
    from sparsekit.train.build import build_detector, load_weights

    dense = micro_weights(tmp_path, "dense")
    detector = build_detector(load_recipe(MICRO, STORE3D))
    with pytest.warns(UserWarning, match="no weights for the 'store3d' strategy's 12 tensors"):
        load_weights(detector, dense, trained=True)
    load_weights(detector, dense)  # fine-tuning from it is what a dense checkpoint is for
