"""Malformed input, tenth audit: a bad value written in a base file is named in that file (not
in the recipe built on it, which does not show it), a key TOML quotes is shown quoted, a
`--set` key in quotes is refused instead of read as a key named `"train`, `metrics
--ra-radius` without the nuScenes-R metrics it changes is refused, and a grid resumed after a
row or seed was removed from its file leaves those runs out of the tables (and keeps their
lines). Every refusal exits with 2 and prints one `error:` line naming the file or option, the
key, the bad value and what is valid."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from malformed import BOX, TINY, grid_file, refused

# --- a bad value in a base file -------------------------------------------------------------


def based_recipe(tmp_path: Path, base_text: str, text: str = "") -> tuple[Path, Path]:
    """A recipe `r.toml` over a base `b.toml` (itself over the tiny base) holding `base_text`."""
    base = tmp_path / "bases" / "b.toml"
    base.parent.mkdir()
    base.write_text(f'base = "{TINY}"\n{base_text}', encoding="utf-8")
    path = tmp_path / "r.toml"
    path.write_text(f'base = "bases/b.toml"\n{text}', encoding="utf-8")
    return path, base


@pytest.mark.parametrize(
    ("base_text", "key", "message"),
    [
        # Before: `r.toml: seeds: unknown key`, in a file that has no `seeds`.
        ("seeds = [0]\n", "seeds", "unknown key; did you mean 'seed'?"),
        ("[model]\nbogus = 1\n", "model.bogus", "unknown key; valid keys: decoder, "),
        ('[train]\nsteps = "x"\n', "train.steps", "got a string 'x'; expected an integer"),
        ("model = 3\n", "model", "expected a table, got int 3"),
    ],
)
def test_a_bad_value_in_a_base_is_named_in_the_base_file(cli, tmp_path, base_text, key, message):
    path, base = based_recipe(tmp_path, base_text)
    line = refused(cli, "check", str(path))
    assert line.startswith(f"error: {base} (base of {path}): {key}: {message}"), line


def test_a_bad_value_the_recipe_sets_over_its_base_is_still_named_in_the_recipe(cli, tmp_path):
    path, _ = based_recipe(tmp_path, "[train]\nsteps = 3\n", '[train]\nsteps = "x"\n')
    line = refused(cli, "check", str(path))
    assert line.startswith(f"error: {path}: train.steps: got a string 'x'"), line


def test_a_base_of_the_base_is_named_where_the_value_is(cli, tmp_path):
    """The chain r.toml -> b.toml -> c.toml, the unknown key in c.toml."""
    path, base = based_recipe(tmp_path, "")
    deeper = tmp_path / "c.toml"
    deeper.write_text(f'base = "{TINY}"\n[data]\nscenes = 3\n', encoding="utf-8")
    base.write_text('base = "../c.toml"\n', encoding="utf-8")
    line = refused(cli, "check", str(path))
    assert line.startswith(f"error: {deeper} (base of {path}): data.scenes: unknown key"), line


# --- keys that TOML quotes ------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "shown"),
    [
        # Before: `train.steps: unknown key`, which reads as the valid key train.steps.
        ('"train.steps" = 3\n', "\"train.steps\": unknown key; did you mean 'train'?"),
        ('[train]\n"steps " = 3\n', "train.\"steps \": unknown key; did you mean 'steps'?"),
        ('[train]\n"" = 3\n', 'train."": unknown key; valid keys: '),
    ],
)
def test_a_key_toml_quotes_is_shown_quoted(cli, tmp_path, text, shown):
    path = tmp_path / "r.toml"
    path.write_text(f'base = "{TINY}"\n{text}', encoding="utf-8")
    assert refused(cli, "check", str(path)).startswith(f"error: {path}: {shown}")


@pytest.mark.parametrize(
    ("setting", "odd"),
    [
        # Before: `(--set "train.steps"=3): "train: unknown key; did you mean 'train'?`.
        ('"train.steps"=3', "'\"train'"),
        ("train.steps[0]=3", "'steps[0]'"),
        ("train.st eps=3", "'st eps'"),
    ],
)
def test_a_set_key_that_is_no_recipe_key_name_is_refused(cli, setting, odd):
    assert refused(cli, "check", str(TINY), "--set", setting) == (
        f"error: --set: {setting!r}: {odd} is no recipe key; write KEY as unquoted names of "
        "letters, digits, _ and - joined by dots, e.g. strategy.tkr=0.3"
    )


# --- metrics options ------------------------------------------------------------------------


def test_a_relevant_area_radius_without_the_nuscenes_r_metrics_is_refused(cli, tmp_path):
    """Before: accepted and ignored (the standard metrics have no relevant area)."""
    gt, pred = tmp_path / "gt.json", tmp_path / "pred.json"
    gt.write_text(json.dumps({"meta": {}, "results": {"s1": [BOX | {"num_pts": 5}]}}))
    pred.write_text(json.dumps({"meta": {}, "results": {"s1": [BOX | {"detection_score": 0.5}]}}))
    args = ["metrics", "--gt", str(gt), "--pred", str(pred), "--ra-radius", "5"]
    assert refused(cli, *args) == (
        "error: --ra-radius: 5 applies only to the nuScenes-R metrics; add --nuscenes-r or drop "
        "--ra-radius"
    )


# --- a grid file edited between a run and its resume ----------------------------------------

ROWS = '[[rows]]\nname = "dense"\n[[rows]]\nname = "random"\nstrategy = { name = "random" }\n'


def finished_grid(tmp_path: Path) -> tuple[Path, Path]:
    """A grid of a dense and a random row whose two runs are finished in OUT (their lines
    written as the grid writes them, so nothing has to be trained)."""
    from sparsekit.grid.expand import load_grid

    path = Path(grid_file(tmp_path, rows=ROWS))
    out = tmp_path / "out"
    out.mkdir()
    lines = [
        {
            "run": run.id,
            "row": run.row,
            "row_index": i,
            "seed": run.seed,
            "grid": "grid",
            "strategy": {"name": run.recipe.strategy.name, "tkr": run.recipe.strategy.tkr},
            "metrics": {"NDS": 0.4 - i / 10, "mAP": 0.3},
            "bench": None,
            "config_sha": run.config_sha,
        }
        for i, run in enumerate(load_grid(path).runs)
    ]
    (out / "results.jsonl").write_text("".join(json.dumps(r) + "\n" for r in lines))
    return path, out


def test_a_row_removed_from_the_grid_is_left_out_of_the_resumed_tables(cli, tmp_path):
    """Before: the removed row stayed in results.md and .csv without a word."""
    path, out = finished_grid(tmp_path)
    kept = (out / "results.jsonl").read_text()
    path.write_text(path.read_text().replace(ROWS, '[[rows]]\nname = "dense"\n'))
    code, stdout, err = cli("grid", str(path), "--out", str(out), "--resume", "--quiet")
    assert code == 0, err
    assert err.strip() == (
        f"warning: {out / 'results.jsonl'}: random-s0 finished but the grid no longer has it (a "
        "row or seed removed); left out of the tables, kept in results.jsonl"
    )
    assert "random" not in (out / "results.md").read_text()
    assert "random" not in (out / "results.csv").read_text()
    assert (out / "results.jsonl").read_text() == kept


def test_a_grid_resumed_unedited_tabulates_every_run_without_a_warning(cli, tmp_path):
    path, out = finished_grid(tmp_path)
    code, _, err = cli("grid", str(path), "--out", str(out), "--resume", "--quiet")
    assert code == 0 and not err.strip(), err
    assert "random" in (out / "results.md").read_text()
