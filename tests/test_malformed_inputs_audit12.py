"""Malformed input, twelfth audit: a `last.pt` whose training state no run of the recipe can
have reached (a position that is no step of it, a query memory of another size, an optimiser
state of NaN, a learning-rate schedule at another step) is refused when `--resume` loads it,
not met with a traceback or a wrong result later; a results.jsonl metric outside [0, 1] or a
latency or speed-up that is not positive is refused before the tables are written; a run
whose line a grid's results.jsonl holds twice is tabulated once (or, of two configurations,
refused), not as two seeds; and `grid --list --out` refuses the runs of another grid (or of a
since-changed run) as `--resume` does, rather than listing them as done. Every refusal exits
with 2, prints one `error:` line naming the file, the key, the bad value and what is valid, and
leaves the files as they were."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch
from malformed import BENCH, MICRO, RECORD, grid_file, refused

# --- a last.pt whose training state no run of the recipe has ---------------------------------

# A two-step run of the micro recipe that train.max_minutes stops after its first step, so that
# a resume has a step left to take.
RESUMED = ["train.steps=2", "train.max_minutes=1e-9"]


def sets(cache: Path) -> list[str]:
    return [a for s in (f"data.cache_dir={cache}", *RESUMED) for a in ("--set", s)]


@pytest.fixture(scope="module")
def stopped(tmp_path_factory) -> Path:
    """The run folder of a micro run stopped after step 1 of 2 (its scene cache beside it)."""
    from sparsekit.cli import main

    root = tmp_path_factory.mktemp("stopped")
    assert main(["train", str(MICRO), "--out", str(root / "run"), *sets(root / "cache")]) == 0
    assert torch.load(root / "run" / "last.pt", weights_only=True)["position"]["step"] == 1
    return root / "run"


def contents(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def resume_spoilt(cli, tmp_path: Path, stopped: Path, spoil) -> tuple[str, Path]:
    """The error line of `--resume` on a copy of `stopped` whose last.pt `spoil` changed, and
    the copy (checked to hold what it held before)."""
    run = tmp_path / "run"
    shutil.copytree(stopped, run)
    state = torch.load(run / "last.pt", weights_only=True)
    spoil(state)
    torch.save(state, run / "last.pt")
    before = contents(run)
    line = refused(
        cli, "train", str(MICRO), "--out", str(run), "--resume", *sets(stopped.parent / "cache")
    )
    assert contents(run) == before
    return line, run


REMEDY = (
    "resume only a run folder written by `sparsekit train` with this recipe, or give a new --out"
)


@pytest.mark.parametrize(
    ("key", "value", "bound"),
    [
        # Before: a traceback (TypeError: '<=' not supported between 'int' and 'str').
        ("step", "x", "a step from 0 to train.steps 2"),
        ("step", None, "a step from 0 to train.steps 2"),
        # Before: the run "trained" without taking a step, its final.pt the weights of step 1.
        ("step", 10**9, "a step from 0 to train.steps 2"),
        ("step", -3, "a step from 0 to train.steps 2"),
        ("step", 1.5, "a step from 0 to train.steps 2"),
        ("epoch", -1, "a count >= 0"),
        ("batch", "x", "a count >= 0"),
    ],
)
def test_a_checkpoint_position_no_run_reaches_is_refused(cli, tmp_path, stopped, key, value, bound):
    line, run = resume_spoilt(
        cli, tmp_path, stopped, lambda state: state["position"].__setitem__(key, value)
    )
    assert line == f"error: {run / 'last.pt'}: position.{key}: {value!r} is not {bound}; {REMEDY}"


def put_slot(name: str, make):
    def spoil(state):
        slots = state["memory"]["slots"]
        slots[name] = make(slots[name])

    return spoil


@pytest.mark.parametrize(
    ("spoil", "problem"),
    [
        # Before: tracebacks from the first step (a layer norm of width 32 given 16, a shape
        # mismatch, a KeyError, SciPy's "matrix contains invalid numeric entries").
        (put_slot("x", lambda x: x[..., :16]), "memory slot 'x' is [1, 20, 16], not [1, 20, 32]"),
        (put_slot("x", lambda x: x[:, :5]), "memory slot 'x' is [1, 5, 32], not [1, 20, 32]"),
        (
            put_slot("x", lambda x: x.fill_(float("nan"))),
            "memory slot 'x' holds values that are not finite",
        ),
        (
            put_slot("valid", lambda v: v.long()),
            "memory slot 'valid' is torch.int64, not floating-point",
        ),
        (
            lambda state: state["memory"]["slots"].pop("score"),
            "memory slots ['ref', 'time', 'valid', 'velocity', 'x']; expected ['ref', 'score', "
            "'time', 'valid', 'velocity', 'x']",
        ),
        (
            lambda state: state["memory"].__setitem__("scenes", []),
            "memory of 0 scenes for 1 batch slots",
        ),
        # Before: `weights ... not finite after step 2 (updated at lr 0.0004); ... lower
        # train.lr`, which the checkpoint's NaN had made so, not the rate.
        (
            lambda state: next(iter(state["optimizer"]["state"].values()))["exp_avg"].fill_(
                float("nan")
            ),
            "the optimizer state holds NaN",
        ),
    ],
)
def test_a_checkpoint_state_no_run_of_the_recipe_holds_is_refused(
    cli, tmp_path, stopped, spoil, problem
):
    line, run = resume_spoilt(cli, tmp_path, stopped, spoil)
    assert line == (
        f"error: {run / 'last.pt'}: holds a training state this run cannot continue "
        f"(ValueError: {problem}); {REMEDY}"
    )


@pytest.mark.parametrize(
    ("key", "value", "shown"),
    [
        # Before: a traceback (TypeError: can only concatenate str (not "int") to str).
        ("last_epoch", "x", "step 'x' from rates [0.0004, 0.0004]"),
        # Before: a traceback (ValueError: zip() argument 2 is shorter than argument 1).
        ("base_lrs", [], "step 1 from rates []"),
        # Before: resumed at the rates of step -50 of the warm-up and cosine.
        ("last_epoch", -50, "step -50 from rates [0.0004, 0.0004]"),
    ],
)
def test_a_checkpoint_schedule_of_another_step_is_refused(
    cli, tmp_path, stopped, key, value, shown
):
    line, run = resume_spoilt(
        cli, tmp_path, stopped, lambda state: state["scheduler"].__setitem__(key, value)
    )
    assert line == (
        f"error: {run / 'last.pt'}: scheduler: holds a schedule at {shown}, where this run is at "
        f"step 1 from [0.0004, 0.0004]; {REMEDY}"
    )


def test_the_checkpoint_as_training_wrote_it_still_resumes(cli, tmp_path, stopped):
    run = tmp_path / "run"
    shutil.copytree(stopped, run)
    code, _, err = cli(
        "train", str(MICRO), "--out", str(run), "--resume", *sets(stopped.parent / "cache")
    )
    assert code == 0, err
    assert torch.load(run / "last.pt", weights_only=True)["position"]["step"] == 2


# --- results.jsonl numbers the tables cannot use ---------------------------------------------


@pytest.mark.parametrize(
    ("record", "message"),
    [
        # Before: results.jsonl, .csv and .md written, then a traceback from matplotlib
        # ("arange: cannot compute length") drawing the frontier.
        (
            RECORD | {"metrics": {"mAP": 1e308}},
            "metrics.mAP is 1e+308; a run record has a fraction in [0, 1] there (NaN or null "
            "where a run has none)",
        ),
        # Before: tabulated as they were.
        (RECORD | {"metrics": {"NDS": 5}}, "metrics.NDS is 5; a run record has a fraction in"),
        (RECORD | {"metrics": {"mkr": -0.5}}, "metrics.mkr is -0.5; a run record has a fraction"),
        # Before: tabulated as 0.00 FPS and a 0.00x speed-up, or a negative latency.
        (
            RECORD | {"bench": BENCH | {"latency_ms": {"total": 0.0, "backbone": 0, "decoder": 0}}},
            "bench.latency_ms.total is 0.0; a timed run record has a number > 0 there",
        ),
        (
            RECORD | {"bench": BENCH | {"speedup": 0}},
            "bench.speedup is 0; a timed run record has a number > 0 there",
        ),
        (
            RECORD | {"bench": BENCH | {"dense_latency_ms": {"total": -2.0}}},
            "bench.dense_latency_ms.total is -2.0; a timed run record has a number > 0 there",
        ),
        (
            RECORD | {"bench": BENCH | {"gflops": {"total": -1}}},
            "bench.gflops.total is -1; a timed run record has a number >= 0 there",
        ),
    ],
)
def test_a_record_number_out_of_its_range_keeps_the_merged_output(cli, tmp_path, record, message):
    shard, out = tmp_path / "shard", tmp_path / "out"
    shard.mkdir()
    out.mkdir()
    (shard / "results.jsonl").write_text(
        json.dumps(record | {"bench": record.get("bench", BENCH)}) + "\n"
    )
    before = json.dumps(RECORD | {"run": "old-s0", "row": "old"}) + "\n"
    (out / "results.jsonl").write_text(before)
    line = refused(cli, "grid", "--merge", str(shard), "--out", str(out))
    assert line.startswith(f"error: {shard / 'results.jsonl'}: line 1: {message}"), line
    assert sorted(p.name for p in out.iterdir()) == ["results.jsonl"]
    assert (out / "results.jsonl").read_text() == before


@pytest.mark.parametrize("value", [0.0, 1.0, float("nan"), None])
def test_a_metric_at_the_ends_of_its_range_or_missing_is_merged(cli, tmp_path, value):
    shard = tmp_path / "shard"
    shard.mkdir()
    line = json.dumps(RECORD | {"bench": BENCH, "metrics": {"mAP": value, "NDS": 0.5}})
    (shard / "results.jsonl").write_text(line + "\n")
    code, _, err = cli("grid", "--merge", str(shard), "--out", str(tmp_path / "out"))
    assert code == 0, err


# --- grid --list --out of lines that are no runs of this grid ---------------------------------


def test_list_with_out_refuses_the_runs_of_another_grid(cli, tmp_path):
    """Before: `dense-s0 ... done`, where --resume refused the same line as another grid's."""
    out = tmp_path / "out"
    out.mkdir()
    (out / "results.jsonl").write_text(json.dumps(RECORD | {"grid": "another"}) + "\n")
    assert refused(cli, "grid", grid_file(tmp_path), "--list", "--out", str(out)) == (
        f"error: {out / 'results.jsonl'}: dense-s0: run 'dense-s0' is of grid 'another', not of "
        "'grid'; resume a grid in its own --out, or give a new --out"
    )


def test_list_with_out_refuses_a_run_finished_with_another_configuration(cli, tmp_path):
    """Before: listed as done, where --resume refused it as changed since."""
    from sparsekit.grid.expand import load_grid

    out = tmp_path / "out"
    out.mkdir()
    path = grid_file(tmp_path)
    (out / "results.jsonl").write_text(json.dumps(RECORD | {"config_sha": "0ld"}) + "\n")
    sha = load_grid(path).runs[0].config_sha
    assert refused(cli, "grid", path, "--list", "--out", str(out)) == (
        f"error: {out / 'results.jsonl'}: dense-s0: run 'dense-s0' finished with another "
        f"configuration (config 0ld, now {sha}); the grid or --set changed. Use a new --out, or "
        "remove its line to redo it"
    )


def test_list_with_out_marks_a_run_of_this_grid_done(cli, tmp_path):
    from sparsekit.grid.expand import load_grid

    out = tmp_path / "out"
    out.mkdir()
    path = grid_file(tmp_path)
    sha = load_grid(path).runs[0].config_sha
    (out / "results.jsonl").write_text(
        json.dumps(RECORD | {"grid": "grid", "config_sha": sha}) + "\n"
    )
    code, text, err = cli("grid", path, "--list", "--out", str(out))
    assert code == 0, err
    assert text.splitlines()[2].split()[:6] == ["dense-s0", "dense", "0", "dense", "1", "done"]


# --- a run's line twice in a grid's own results.jsonl -----------------------------------------


def finished_twice(tmp_path: Path, first_sha: str | None = None) -> tuple[str, Path]:
    """A grid of one dense row whose OUT/results.jsonl holds its run's line twice (as after
    joining two results files by hand), the first finished earlier, with other numbers (and
    `first_sha` for its configuration)."""
    from sparsekit.grid.expand import load_grid

    path = grid_file(tmp_path)
    sha = load_grid(path).runs[0].config_sha
    line = RECORD | {"grid": "grid", "config_sha": sha, "bench": BENCH}
    first = line | {"metrics": {"NDS": 0.2, "mAP": 0.1}, "finished_at": "2026-01-01T00:00:00"}
    second = line | {"metrics": {"NDS": 0.4, "mAP": 0.3}, "finished_at": "2026-01-02T00:00:00"}
    if first_sha is not None:
        first["config_sha"] = first_sha
    out = tmp_path / "out"
    out.mkdir()
    (out / "results.jsonl").write_text(json.dumps(first) + "\n" + json.dumps(second) + "\n")
    return path, out


def test_a_run_listed_twice_is_tabulated_once_as_a_merge_keeps_it(cli, tmp_path):
    """Before: `2 runs, 1 rows, seeds [0]`, the row's NDS `0.3000 ± 0.1414`: one seed counted
    as two."""
    path, out = finished_twice(tmp_path)
    lines = (out / "results.jsonl").read_text()
    code, _, err = cli("grid", path, "--out", str(out), "--resume", "--quiet")
    assert code == 0, err
    table = (out / "results.md").read_text(encoding="utf-8")
    assert "1 runs, 1 rows, seeds [0]." in table
    assert "| dense | dense | 1 | — | — | 0.2000 | 0.1000 |" in table
    assert (out / "results.jsonl").read_text() == lines


def test_a_run_listed_twice_with_two_configurations_is_refused(cli, tmp_path):
    """Before: only the last line's configuration was checked, and the tables averaged the
    earlier line, of another configuration, in."""
    path, out = finished_twice(tmp_path, first_sha="0ld")
    before = contents(out)
    line = refused(cli, "grid", path, "--out", str(out), "--resume", "--quiet")
    sha = json.loads((out / "results.jsonl").read_text().splitlines()[1])["config_sha"]
    assert line == (
        f"error: {out / 'results.jsonl'}: dense-s0: run 'dense-s0' is there twice, of two "
        f"configurations (config 0ld and {sha}); keep the line of the configuration the grid "
        "runs, and remove the other"
    )
    assert contents(out) == before


def test_a_negative_denoising_noise_is_refused(cli, tmp_path):
    """Before: accepted (the noise is symmetric, so it trained as its absolute value)."""
    line = refused(
        cli, "train", str(MICRO), "--out", str(tmp_path / "o"), "--set", "model.decoder.dn_noise=-1"
    )
    assert line == (
        f"error: {MICRO} (--set model.decoder.dn_noise=-1): model.decoder.dn_noise: -1.0 is "
        "negative; give the noise as a fraction of the box size, 0 or more, e.g. 1.0"
    )
    assert not (tmp_path / "o").exists()
