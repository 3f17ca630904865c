"""Malformed input on the command line, eighth audit: options that another option makes
meaningless (`grid --merge --list`, `bench --sweep` of several recipes), an empty `--shard`,
device indices no machine has, `--set` of a whole table, a recipe that training would
overwrite, a sweep plot written after the timing it needs and a Ctrl-C during training. Every
case exits with 2 and prints one `error:` line naming the option or file, what is wrong and
what is valid, before any work starts, and nothing already written is lost."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from malformed import MICRO, RECORD, ROOT, grid_file, recipe, refused


@pytest.fixture
def untimed(monkeypatch):
    """`bench` that must refuse before timing: the timing itself fails the test."""
    import sparsekit.bench.measure

    def measure(*args, **kwargs):
        raise AssertionError("timed before the options were checked")

    monkeypatch.setattr(sparsekit.bench.measure, "measure", measure)


# --- grid -----------------------------------------------------------------------------------


def test_an_empty_shard_is_refused_not_read_as_the_whole_grid(cli, tmp_path):
    """Before: `--shard ""` (an unset "$SHARD") listed, or ran, every run of the grid."""
    line = refused(cli, "grid", grid_file(tmp_path), "--list", "--shard", "")
    assert line == "error: --shard: '' is not I/N with 0 <= I < N; write e.g. 0/4"


@pytest.mark.parametrize(
    "option", [["--list"], ["--shard", "0/2"], ["--nproc", "2"], ["--set", "train.steps=2"]]
)
def test_an_option_merge_would_ignore_is_refused_before_writing(cli, tmp_path, option):
    """Before: ignored; `--merge --list` even wrote the merged output it promises not to."""
    shard = tmp_path / "shard"
    shard.mkdir()
    (shard / "results.jsonl").write_text(json.dumps(RECORD) + "\n")
    out = tmp_path / "merged"
    line = refused(cli, "grid", "--merge", str(shard), "--out", str(out), *option)
    assert line == (
        f"error: {option[0]}: does not apply to --merge, which combines the finished runs of "
        f"shard outputs as they are; drop {option[0]}, or run `sparsekit grid GRID {option[0]} "
        "...`"
    )
    assert not out.exists()


# --- bench ----------------------------------------------------------------------------------


def test_a_sweep_of_several_recipes_is_refused_before_timing(cli, tmp_path, untimed):
    """Before: the sweep timed the first recipe and dropped the others without a word."""
    other = recipe(tmp_path)
    line = refused(cli, "bench", str(MICRO), other, "--sweep", "tokens")
    assert line == (
        f"error: --sweep: sweeps one recipe, and 2 were given ({MICRO}, {other}); give one "
        "RECIPE with --sweep, or drop --sweep to compare the recipes"
    )


def test_a_default_sweep_plot_path_that_is_a_folder_is_refused_before_timing(
    cli, tmp_path, monkeypatch, untimed
):
    """Before: only a --plot given was checked; the default sweep-tokens.png was found to be
    a folder after all the timing, with the progress bars above the error."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "sweep-tokens.png").mkdir()
    line = refused(cli, "bench", str(MICRO), "--sweep", "tokens")
    assert line == "error: sweep-tokens.png: is a folder; give a file such as sweep.png"


def test_a_sweep_plot_that_fails_to_write_keeps_the_earlier_one(cli, tmp_path, monkeypatch):
    """Before: the figure was written in place, so a full disk (or a kill) left half of it
    where the earlier figure had been."""
    import matplotlib.figure

    import sparsekit.bench.measure

    latency = {"total": 2.0, "backbone": 1.5, "decoder": 0.5}
    monkeypatch.setattr(
        sparsekit.bench.measure, "measure", lambda recipes, **kw: [{"latency_ms": latency}] * 3
    )

    def savefig(self, target, **kwargs):
        Path(target).write_bytes(b"half a pic")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", savefig)
    plot = tmp_path / "s.png"
    plot.write_bytes(b"the earlier figure")
    line = refused(cli, "bench", str(MICRO), "--sweep", "tokens", "--plot", str(plot), "--json")
    assert line == f"error: {plot}: cannot write the plot ([Errno 28] No space left on device)"
    assert plot.read_bytes() == b"the earlier figure"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.png"]


@pytest.mark.parametrize(
    ("device", "message"),
    [
        ("cpu:1", "'cpu:1': there is one CPU device; use cpu"),
        ("cuda:3", "'cuda:3': this machine has 1 CUDA device; use cuda or cuda:0 to cuda:0"),
    ],
)
def test_a_device_index_the_machine_lacks_is_refused(cli, monkeypatch, untimed, device, message):
    """Before: cpu:1 was timed and reported as a device of its own; cuda:3 on a machine of one
    GPU passed the check and failed in torch."""
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    line = refused(cli, "bench", str(MICRO), "--device", device)
    assert line == f"error: --device: {message}"


# --- --set of a whole table -----------------------------------------------------------------


def test_a_set_table_merges_into_the_recipe_s_table(cli):
    """Before: the value replaced the table, so `train={steps=3}` dropped the recipe's
    `init` (training silently from scratch) and `data={}` reset every data key."""
    path = ROOT / "recipes" / "tiny" / "random-1_2.toml"
    code, plain, _ = cli("check", str(path))
    assert code == 0 and 'init = "' in plain
    code, out, err = cli("check", str(path), "--set", "train={steps=3}", "--set", "data={}")
    assert code == 0, err
    assert out == plain.replace("[train]\nsteps = 1500\n", "[train]\nsteps = 3\n") != plain


# --- train ----------------------------------------------------------------------------------


def test_training_into_the_folder_of_its_recipe_keeps_the_recipe(cli, tmp_path):
    """Before: the run wrote its resolved recipe over the one it was given (base, comments
    and all gone)."""
    run = tmp_path / "exp"
    run.mkdir()
    mine = run / "recipe.toml"
    text = f'# my experiment\nbase = "{MICRO}"\n[data]\ncache_dir = "{tmp_path / "cache"}"\n'
    mine.write_text(text, encoding="utf-8")
    line = refused(cli, "train", str(mine), "--out", str(run))
    assert line == (
        f"error: {mine}: is the recipe given and also where this run writes its resolved "
        f"recipe, which would replace it; move the recipe out of {run}, or give a new --out"
    )
    assert mine.read_text(encoding="utf-8") == text
    assert sorted(p.name for p in run.iterdir()) == ["recipe.toml"]


def test_training_into_the_folder_of_a_base_keeps_the_base(cli, tmp_path):
    """Before: only the recipe given was looked at, so a recipe whose base is OUT/recipe.toml
    had that base replaced by its resolved self."""
    run = tmp_path / "exp"
    run.mkdir()
    base = run / "recipe.toml"
    text = f'# the shared base\nbase = "{MICRO}"\n[data]\ncache_dir = "{tmp_path / "c"}"\n'
    base.write_text(text, encoding="utf-8")
    child = tmp_path / "child.toml"
    child.write_text('base = "exp/recipe.toml"\n[train]\nsteps = 2\n', encoding="utf-8")
    line = refused(cli, "train", str(child), "--out", str(run))
    assert line == (
        f"error: {base}: is a base of {child} and also where this run writes its resolved "
        f"recipe, which would replace it; move the recipe out of {run}, or give a new --out"
    )
    assert base.read_text(encoding="utf-8") == text


def micro_run(tmp_path: Path) -> list[str]:
    cache = f"data.cache_dir={tmp_path / 'cache'}"
    sets = [cache, "train.steps=3", "train.checkpoint_every=1", "train.log_every=1"]
    return [str(MICRO), "--out", str(tmp_path / "run"), *[a for s in sets for a in ("--set", s)]]


def test_a_ctrl_c_while_a_checkpoint_is_written_keeps_the_last_one_and_says_so(
    cli, tmp_path, monkeypatch
):
    """Before: the line said only `interrupted; continue ...`, glued to the progress bar,
    which was drawn again after it."""
    saved: list[bytes] = []
    save = torch.save

    def interrupt_second(payload, target, *args, **kwargs):
        if saved:  # the second checkpoint, half written when the Ctrl-C comes
            Path(target).write_bytes(b"half a checkpoint")
            raise KeyboardInterrupt
        save(payload, target, *args, **kwargs)
        saved.append(Path(target).read_bytes())

    monkeypatch.setattr(torch, "save", interrupt_second)
    run = tmp_path / "run"
    code, _, err = cli("train", *micro_run(tmp_path))
    assert code == 130
    assert err.rstrip("\n").split("\n")[-1] == (
        f"interrupted; {run / 'last.pt'}, the last checkpoint, is intact; continue with the "
        f"same command and --resume (--out {run})"
    )
    assert (run / "last.pt").read_bytes() == saved[0]
    assert sorted(p.name for p in run.iterdir()) == ["last.pt", "metrics.jsonl", "recipe.toml"]


def test_a_ctrl_c_before_the_first_checkpoint_does_not_advise_resume(cli, tmp_path, monkeypatch):
    """Before: it advised --resume, which then refused ("nothing to resume: no last.pt")."""
    from sparsekit.train import loop

    def interrupt(self, batch):
        raise KeyboardInterrupt

    monkeypatch.setattr(loop.Trainer, "step", interrupt)
    run = tmp_path / "run"
    code, _, err = cli("train", *micro_run(tmp_path))
    assert code == 130
    assert err.rstrip("\n").split("\n")[-1] == (
        f"interrupted before the first checkpoint; nothing to resume in {run}: run the same "
        "command again (without --resume) to start over"
    )
    assert not (run / "last.pt").exists()


def test_a_cache_variable_naming_an_unknown_home_is_one_line(cli, monkeypatch):
    monkeypatch.setenv("SPARSEKIT_CACHE", "~nosuchuser-sparsekit/cache")
    assert refused(cli, "data", "prepare", str(MICRO)) == (
        "error: $SPARSEKIT_CACHE: '~nosuchuser-sparsekit/cache' names a home folder this "
        "machine does not know; set $SPARSEKIT_CACHE to an absolute path, or [data] cache_dir"
    )


def test_a_distance_plot_that_fails_to_write_keeps_the_earlier_one(tmp_path, monkeypatch):
    """Before: `sparsekit relevance`'s cdf.png (and viz's pictures, written the same way now)
    was written in place, so a kill or a full disk left half a file."""
    import matplotlib.figure

    from sparsekit.eval.relevance import plot_distance_cdf

    path = tmp_path / "cdf.png"
    plot_distance_cdf(np.array([0.5, 2.0, 7.0]), path, margin=1.2)
    before = path.read_bytes()
    assert before.startswith(b"\x89PNG")

    def savefig(self, target, **kwargs):
        Path(target).write_bytes(b"half a pic")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", savefig)
    with pytest.raises(OSError, match="No space"):
        plot_distance_cdf(np.array([1.0]), path, margin=1.2)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["cdf.png"]
