"""Malformed input, thirteenth audit: a strategy value that only meeting the detector shows to
be wrong (keep ratios that are not one per site, a ToC3D schedule of more stages than the
sites, SToRe3D's supplement table on a backbone without its sites) is named where it is
written, as a value the recipe check refuses is: in the base file that writes it, beside the
`--set` (or the grid row's `set`) that wrote it, by the key that makes it (`lkr_table`,
`schedule`, `tokens.layers`), not by a key nobody gave; an optional number (DynamicViT's `rho`)
that is NaN or infinite says that it must be finite, not that it must be a number; a grid's
(or its bench's) `set` of a `[strategy]` key that a row naming another strategy replaces is
refused, not dropped without a word; `check` warns of a distilling strategy without the
teacher that `train` refuses to miss; and the demo, which resumes what it finds in `--out`,
refuses a folder holding no demo's output instead of running among its files. Every refusal
exits with 2 and prints one `error:` line naming the file or option, the key, the bad value and
what is valid, before any work, and leaves the files as they were.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import pytest
from malformed import MICRO, grid_file, refused

# The micro recipe's backbone: 2 blocks, block 1 global. The default token sites are the inner
# global blocks (neither block 0 nor the last) but the first of them, else the middle block:
# block 1 is the last, so the one site is 2 // 2 = 1. Three keep ratios are not one per site.
RATIOS = "strategy.tokens.ratios=[0.5, 0.4, 0.3]"
PER_SITE = "strategy.tokens.ratios: 3 values for the 1 sites [1]"
RANDOM = 'strategy.name="random"'


def sets(*texts: str) -> list[str]:
    return [a for t in texts for a in ("--set", t)]


# --- a value the detector refuses, named where it is written ---------------------------------


def based(tmp_path: Path) -> tuple[Path, Path]:
    """r.toml over b.toml over the micro recipe; b.toml writes the random strategy's ratios."""
    base = tmp_path / "b.toml"
    base.write_text(
        f'base = "{MICRO}"\n[strategy]\nname = "random"\n[strategy.tokens]\n'
        "ratios = [0.5, 0.4, 0.3]\n",
        encoding="utf-8",
    )
    path = tmp_path / "r.toml"
    path.write_text('base = "b.toml"\nseed = 1\n', encoding="utf-8")
    return path, base


@pytest.mark.parametrize("command", ["check", "train", "bench"])
def test_ratios_a_base_writes_are_named_in_the_base(cli, tmp_path, command):
    """Before: `error: r.toml: strategy.tokens.ratios: ...`, a file without those ratios
    (the recipe check names the base for its own refusals: audit 10)."""
    path, base = based(tmp_path)
    args = {"train": ["--out", str(tmp_path / "out")], "bench": ["--repeats", "1"]}
    line = refused(cli, command, str(path), *args.get(command, []))
    assert line.startswith(f"error: {base.resolve()} (base of {path}): {PER_SITE} "), line
    assert not (tmp_path / "out").exists()


def test_ratios_the_recipe_writes_over_its_base_are_named_in_the_recipe(cli, tmp_path):
    path, _ = based(tmp_path)
    path.write_text(
        'base = "b.toml"\n[strategy]\nname = "random"\n[strategy.tokens]\n'
        "ratios = [0.5, 0.4, 0.3]\n",
        encoding="utf-8",
    )
    line = refused(cli, "check", str(path))
    assert line.startswith(f"error: {path}: {PER_SITE} "), line


@pytest.mark.parametrize("command", ["check", "train", "bench"])
def test_ratios_a_set_writes_are_named_with_the_set(cli, tmp_path, command):
    """Before: `error: micro.toml: strategy.tokens.ratios: ...`: the file, which holds no
    ratios, blamed for the command line's value."""
    args = {"train": ["--out", str(tmp_path / "out")], "bench": ["--repeats", "1"]}
    line = refused(cli, command, str(MICRO), *sets(RANDOM, RATIOS), *args.get(command, []))
    assert line.startswith(f"error: {MICRO} (--set {RATIOS}): {PER_SITE} "), line
    assert not (tmp_path / "out").exists()


def test_a_set_of_another_key_leaves_the_file_named(cli, tmp_path):
    path, base = based(tmp_path)
    line = refused(cli, "check", str(path), *sets("strategy.tkr=0.5"))
    assert line.startswith(f"error: {base.resolve()} (base of {path}): {PER_SITE} "), line


RANDOM_ROW = '[[rows]]\nname = "r"\nstrategy = {name = "random"}\n'


def test_a_grid_names_the_set_that_wrote_ratios_the_detector_refuses(cli, tmp_path):
    """Before: `grid.toml: rows[0].strategy.tokens.ratios: (row 'r') ...`: the row, which
    writes no ratios, for the command line's `--set` (a value the recipe check refuses was
    already named with its `--set`)."""
    path = grid_file(tmp_path, rows=RANDOM_ROW)
    line = refused(cli, "grid", path, "--list", *sets(RATIOS))
    assert line.startswith(f"error: {path} (--set {RATIOS}): {PER_SITE.split(': ')[0]}: "), line
    assert "(row 'r') 3 values for the 1 sites [1]" in line


def test_a_grid_names_the_row_set_that_wrote_ratios_the_detector_refuses(cli, tmp_path):
    """Before: `rows[0].strategy.tokens.ratios`, a key the grid file does not hold."""
    path = grid_file(tmp_path, rows=f"{RANDOM_ROW}set = [{RATIOS!r}]\n")
    line = refused(cli, "grid", path, "--list")
    assert line.startswith(f"error: {path}: rows[0].set: {RATIOS!r}: {PER_SITE.split(': ')[0]}: ")
    assert "(row 'r') 3 values for the 1 sites [1]" in line


def test_a_grid_row_s_own_ratios_are_still_named_in_the_row(cli, tmp_path):
    row = (
        '[[rows]]\nname = "r"\nstrategy = {name = "random", tokens = {ratios = [0.5, 0.4, 0.3]}}\n'
    )
    line = refused(cli, "grid", grid_file(tmp_path, rows=row), "--list")
    assert ": rows[0].strategy.tokens.ratios: (row 'r') 3 values for the 1 sites [1]" in line


# --- ToC3D: the stage count names the key that makes it -------------------------------------

# ToC3D's schedules: `fast` (0.7, 0.5, 0.5) and `faster` (0.5, 0.4, 0.3) have three stages;
# `auto` takes `fast` for tkr >= 0.5, scaled so that its last stage keeps tkr and capped at 1:
# at tkr 1, [1.0, 1.0, 1.0]. The micro backbone's 2 blocks hold at most 2 stages.
TOC3D = 'strategy.name="toc3d"'


def test_toc3d_sites_fewer_than_the_schedule_s_stages_name_the_sites(cli):
    """Before: `strategy.tokens.ratios: 3 stage ratios for 2 stages at blocks [0, 1]`, of
    ratios nobody gave, and the file, not the `--set` of the sites."""
    line = refused(cli, "check", str(MICRO), *sets(TOC3D, "strategy.tokens.layers=[0, 1]"))
    assert line.startswith(
        f"error: {MICRO} (--set strategy.tokens.layers=[0, 1]): strategy.tokens.layers: [0, 1] "
        "makes 2 stages, and schedule 'auto' keeps 3 stage ratios "
    ), line
    assert "give tokens.ratios with one keep ratio per stage" in line


def test_toc3d_default_sites_fewer_than_the_schedule_s_stages_name_the_schedule(cli):
    line = refused(cli, "check", str(MICRO), *sets(TOC3D))
    assert line.startswith(
        f"error: {MICRO}: strategy.schedule: 'auto' keeps 3 stage ratios [1.0, 1.0, 1.0], and "
        "the default sites of the 2-block backbone make 2 stages, at blocks [0, 1]; "
    ), line
    assert "give tokens.ratios with one keep ratio per stage" in line


def test_toc3d_ratios_given_for_other_stages_still_name_the_ratios(cli):
    ratios = "strategy.tokens.ratios=[0.5, 0.4, 0.3]"
    line = refused(cli, "check", str(MICRO), *sets(TOC3D, ratios))
    assert line.startswith(
        f"error: {MICRO} (--set {ratios}): strategy.tokens.ratios: 3 stage ratios for 2 stages "
        "at blocks [0, 1]; give one per stage"
    ), line


def test_toc3d_ratios_one_per_stage_still_pass(cli):
    code, out, err = cli("check", str(MICRO), *sets(TOC3D, "strategy.tokens.ratios=[0.5, 0.4]"))
    assert code == 0, err


# --- an optional number that is not finite --------------------------------------------------


@pytest.mark.parametrize("value", ["nan", "inf", "-inf"])
def test_a_non_finite_optional_number_says_it_must_be_finite(cli, value):
    """DynamicViT's `rho` (a number, or unset for tkr's root). Before: `got float nan;
    expected a number`, though NaN is a float: what it must be is finite."""
    rho = f"strategy.rho={value}"
    line = refused(cli, "check", str(MICRO), *sets('strategy.name="dynamicvit"', rho))
    assert (
        line == f"error: {MICRO} (--set {rho}): strategy.rho: got {value}; expected a finite number"
    )


@pytest.mark.parametrize(
    ("value", "message"),
    [
        ("true", "got a boolean True; expected a number"),
        ('"a"', "got a string 'a'; expected a number"),
    ],
)
def test_an_optional_number_of_another_type_is_still_named_as_such(cli, value, message):
    rho = f"strategy.rho={value}"
    line = refused(cli, "check", str(MICRO), *sets('strategy.name="dynamicvit"', rho))
    assert line == f"error: {MICRO} (--set {rho}): strategy.rho: {message}"


# --- a grid's `set` of a strategy key a row replaces ----------------------------------------


def test_a_grid_set_of_a_strategy_key_a_row_replaces_is_refused(cli, tmp_path):
    """A row naming another strategy than the recipe's starts a fresh `[strategy]` table,
    after the grid's `set`. Before: `set = ["strategy.tkr=0.3"]` listed the random row at
    tkr 1 (and the dense row at 0.3), without a word."""
    rows = '[[rows]]\nname = "d"\n' + RANDOM_ROW
    path = grid_file(tmp_path, top='set = ["strategy.tkr=0.3"]\n', rows=rows)
    line = refused(cli, "grid", path, "--list")
    assert line.startswith(
        f"error: {path}: set: 'strategy.tkr=0.3' does not reach row 'r', whose strategy "
        "'random' replaces the [strategy] table it sets; "
    ), line
    assert "write tkr = 0.3 in the row's strategy" in line


def test_a_grid_set_of_a_strategy_key_the_rows_merge_into_still_lists(cli, tmp_path):
    """A row that keeps the recipe's strategy merges its keys over the set's."""
    top = 'set = ["strategy.tkr=0.3"]\n'
    code, out, err = cli("grid", grid_file(tmp_path, top=top), "--list")
    assert code == 0, err
    assert "dense-s0  dense  0     dense 0.3" in out


def test_a_bench_set_of_a_strategy_key_a_row_replaces_is_refused(cli, tmp_path):
    """The same for `[bench] set`, which a row's bench recipe takes before the row's strategy.
    Before: the random row was timed at tkr 1, the set's 0.3 dropped."""
    path = Path(grid_file(tmp_path, rows=RANDOM_ROW))
    text = path.read_text(encoding="utf-8")
    path.write_text(text.replace("[bench]\n", '[bench]\nset = ["strategy.tkr=0.3"]\n'))
    line = refused(cli, "grid", str(path), "--list")
    assert line.startswith(
        f"error: {path}: bench.set: 'strategy.tkr=0.3' does not reach row 'r', whose strategy "
        "'random' replaces the [strategy] table it sets; "
    ), line


def test_a_dense_row_may_drop_the_shared_keys_a_grid_set_gives(cli, tmp_path):
    """Dense takes the keys every thinning strategy shares and ignores them."""
    rows = '[[rows]]\nname = "d"\nstrategy = {name = "dense"}\n'
    top = 'set = ["strategy.name=\\"random\\"", "strategy.tkr=0.3"]\n'
    code, out, err = cli("grid", grid_file(tmp_path, top=top, rows=rows), "--list")
    assert code == 0, err


@pytest.mark.parametrize("where", ["row", "command line"])
def test_a_grid_set_of_a_strategy_key_written_again_later_still_lists(cli, tmp_path, where):
    """The row's `set` and `--set` come after the row's strategy: the key is not dropped."""
    row = RANDOM_ROW + ('set = ["strategy.tkr=0.5"]\n' if where == "row" else "")
    path = grid_file(tmp_path, top='set = ["strategy.tkr=0.3"]\n', rows=row)
    extra = sets("strategy.tkr=0.5") if where == "command line" else []
    code, out, err = cli("grid", path, "--list", *extra)
    assert code == 0, err
    assert "r-s0  r  0     random 0.5" in out


# --- a distilling strategy without its teacher ----------------------------------------------

DYNAMICVIT = 'strategy.name="dynamicvit"'


def test_check_warns_of_a_teacher_train_would_refuse_to_miss(cli_process):
    """DynamicViT distils (`distill_weight` 0.5 by default) from the dense detector that
    `train.init` holds: `train` refuses an empty init before any step. Before: `check` passed
    the recipe without a word. A warning, not an error: eval and bench need no teacher."""
    done = cli_process("check", str(MICRO), *sets(DYNAMICVIT))
    assert done.returncode == 0 and "[strategy]" in done.stdout
    assert done.stderr.splitlines() == [
        f"warning: {MICRO}: train.init: strategy 'dynamicvit' distils from a dense teacher, whose "
        "weights train.init gives, but it is empty; set train.init to the dense checkpoint (e.g. "
        "checkpoints/tiny-dense.pt), or set strategy.distill_weight = 0 (before train refuses it)"
    ]


@pytest.mark.parametrize("extra", ["strategy.distill_weight=0", "train.init='c.pt'"])
def test_check_does_not_warn_of_a_teacher_that_is_not_wanted_or_given(cli, extra):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        code, _, err = cli("check", str(MICRO), *sets(DYNAMICVIT, extra))
    assert code == 0, err
    assert not [w for w in caught if "distils" in str(w.message)]


def test_train_still_refuses_the_missing_teacher_before_any_work(cli, tmp_path):
    line = refused(cli, "train", str(MICRO), "--out", str(tmp_path / "o"), *sets(DYNAMICVIT))
    assert line.startswith(f"error: {MICRO}: train.init: strategy 'dynamicvit' distils ")
    assert not (tmp_path / "o").exists()


# --- the demo in a folder that holds no demo --------------------------------------------------


def test_the_demo_refuses_a_folder_of_other_files_before_any_work(cli, tmp_path):
    """The demo resumes whatever non-empty folder `--out` names, unasked (it has no --resume).
    Before: it ran its grid there, writing grid.toml, runs/ and its tables among the files (of
    a training run, here). `grid --resume` is the user's explicit word and is left as it was."""
    out = tmp_path / "run"
    out.mkdir()
    (out / "notes.txt").write_text("mine\n", encoding="utf-8")
    line = refused(cli, "demo", "--out", str(out))
    assert line == (
        f"error: {out}: holds no earlier demo's output (grid.toml, results.jsonl, runs/ or "
        "pretrain/) to continue; give a new (or empty) --out, or the folder of the demo to "
        "continue"
    )
    assert [p.name for p in out.iterdir()] == ["notes.txt"]


# --- SToRe3D's supplement table on a backbone without its sites ------------------------------


def test_a_supplement_table_beyond_the_backbone_names_the_table(cli):
    """`lkr_table = "vit-b"` takes the supplement's 0-based token sites 5, 7, 9 of the 12-block
    ViT-B (and refuses tokens.layers beside it). Before: `strategy.tokens.layers: [5, 7, 9]
    has a layer beyond the detector's 2; use 0 .. 1`, a key the recipe does not (and may not)
    set, and the file for the `--set` that chose the table."""
    table = 'strategy.lkr_table="vit-b"'
    line = refused(
        cli, "check", str(MICRO), *sets('strategy.name="store3d"', "strategy.tkr=0.5", table)
    )
    assert line == (
        f"error: {MICRO} (--set {table}): strategy.lkr_table: 'vit-b' is the supplement's "
        "schedule of the 12-block vit-b (token sites [5, 7, 9], 0-based), and this detector's "
        "backbone has 2 blocks; use lkr_table = 'none' (the quadratic schedule at tkr), or a "
        "12-block backbone"
    ), line


def test_a_supplement_table_of_another_vit_is_refused_though_its_sites_fit(cli):
    """The vit-b table on a 24-block backbone: its sites 5, 7, 9 exist there, but thinning
    before them and reactivating before block 23 is neither table's schedule. Before:
    accepted."""
    vit_l = ["model.vit.depth=24", "model.vit.global_layers=[2, 5, 8, 11, 14, 17, 20, 23]"]
    store3d = ['strategy.name="store3d"', "strategy.tkr=0.5", 'strategy.lkr_table="vit-b"']
    line = refused(cli, "check", str(MICRO), *sets(*vit_l, *store3d, 'strategy.warmup="flat"'))
    assert "strategy.lkr_table: 'vit-b' is the supplement's schedule of the 12-block" in line
    assert "backbone has 24 blocks" in line


def test_a_supplement_table_on_its_backbone_still_passes(cli):
    vit_b = ["model.vit.depth=12", "model.vit.global_layers=[2, 5, 8, 11]"]
    store3d = ['strategy.name="store3d"', "strategy.tkr=0.5", 'strategy.lkr_table="vit-b"']
    store3d.append('strategy.warmup="flat"')
    code, _, err = cli("check", str(MICRO), *sets(*vit_b, *store3d))
    assert code == 0, err


# --- SToRe3D's token relevance weight without thinned tokens -------------------------------

STORE3D = ['strategy.name="store3d"', "strategy.tkr=0.5", 'strategy.warmup="flat"']


@pytest.mark.parametrize(
    ("off", "why"),
    [
        ('strategy.prune="objects"', "prune = 'objects'"),
        ("strategy.tokens.enabled=false", "tokens.enabled = false"),
    ],
)
def test_a_token_relevance_weight_without_thinned_tokens_is_refused(cli, off, why):
    """`lambda_tok` weighs the KL loss of the backbone sites' token relevance, which only a
    stream of thinned tokens has scorers for. Before: accepted and trained without the loss
    (no `strategy.token_relevance` in metrics.jsonl), without a word."""
    line = refused(cli, "check", str(MICRO), *sets(*STORE3D, off, "strategy.lambda_tok=1"))
    assert line == (
        f"error: {MICRO} (--set strategy.lambda_tok=1): strategy.lambda_tok: 1 weighs the token "
        f"relevance loss, but {why} thins no tokens, so no token scorer learns from it; set "
        "lambda_tok = 0, or thin the tokens (prune = 'images' or 'both', tokens.enabled = true)"
    )


@pytest.mark.parametrize("prune", ["images", "both"])
def test_a_token_relevance_weight_with_thinned_tokens_still_passes(cli, prune):
    extra = [f'strategy.prune="{prune}"', "strategy.lambda_tok=1"]
    code, _, err = cli("check", str(MICRO), *sets(*STORE3D, *extra))
    assert code == 0, err
