"""Two rows of a grid that resolve to the same settings under different names are refused before
any work: the grid would train the same run twice. Repetition goes through `seeds`."""

from __future__ import annotations

import pytest
from grid_builders import HEADER, MICRO, write_grid

from sparsekit.errors import UserError
from sparsekit.grid.expand import load_grid

RANDOM = '[[rows]]\nname = "random-0.5"\nstrategy = { name = "random", tkr = 0.5 }\n'


def one_error_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert "Traceback" not in err
    return lines[0]


def refusal(first: str, second: str, index: int) -> str:
    return (
        f"rows[{index}]: rows {first!r} and {second!r} resolve to the same settings (the same "
        "training recipe, --set included), so the grid would train the same run twice; "
        "change or drop one, and repeat a row through seeds (e.g. seeds = [0, 1, 2])"
    )


def test_two_rows_with_the_same_keys_under_other_names_are_refused_naming_both(tmp_path, cli):
    path = write_grid(tmp_path, HEADER + RANDOM + RANDOM.replace("random-0.5", "again"))
    code, _, err = cli("grid", str(path), "--out", str(tmp_path / "out"))
    assert code == 2
    assert one_error_line(err) == f"error: {path}: " + refusal("random-0.5", "again", 1)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    "spelling",
    [
        'recipe = "random.toml"\nbench_recipe = "random.toml"\nnote = "another note"\n',
        'set = [\'strategy.name="random"\', "strategy.tkr=0.5"]\nbench_recipe = "random.toml"\n',
    ],
    ids=["recipe-file", "set"],
)
def test_rows_that_spell_the_same_settings_differently_are_refused(tmp_path, cli, spelling):
    (tmp_path / "random.toml").write_text(
        f'base = "{MICRO}"\n[strategy]\nname = "random"\ntkr = 0.5\n'
    )
    path = write_grid(tmp_path, HEADER + RANDOM + '[[rows]]\nname = "twin"\n' + spelling)
    code, _, err = cli("grid", str(path), "--list")
    assert code == 2
    assert one_error_line(err) == f"error: {path}: " + refusal("random-0.5", "twin", 1)


def test_rows_made_the_same_by_set_on_the_command_line_are_refused(tmp_path, cli):
    rows = RANDOM + RANDOM.replace("0.5", "0.3")
    path = write_grid(tmp_path, HEADER + rows)
    assert cli("grid", str(path), "--list")[0] == 0
    code, _, err = cli("grid", str(path), "--list", "--set", "strategy.tkr=0.4")
    assert code == 2
    assert one_error_line(err) == f"error: {path}: " + refusal("random-0.5", "random-0.3", 1)


def test_duplicate_rows_are_refused_at_every_number_of_seeds(tmp_path):
    text = HEADER.replace("seeds = [0]", "seeds = [0, 1, 2]")
    path = write_grid(tmp_path, text + RANDOM + RANDOM.replace("random-0.5", "again"))
    with pytest.raises(UserError) as info:
        load_grid(path)
    assert info.value.line() == f"{path}: " + refusal("random-0.5", "again", 1)


def test_a_row_repeated_through_seeds_runs_once_per_seed(tmp_path):
    path = write_grid(tmp_path, HEADER.replace("seeds = [0]", "seeds = [0, 1, 2]") + RANDOM)
    assert [r.id for r in load_grid(path).runs] == [
        "random-0.5-s0",
        "random-0.5-s1",
        "random-0.5-s2",
    ]


def test_rows_that_differ_in_one_fine_tuning_key_are_both_run(tmp_path):
    rows = RANDOM + RANDOM.replace("random-0.5", "longer") + "finetune = { steps = 2 }\n"
    grid = load_grid(write_grid(tmp_path, HEADER + rows))
    assert [(r.row, r.recipe.train.steps) for r in grid.runs] == [("random-0.5", 1), ("longer", 2)]


def test_rows_that_differ_only_in_their_bench_recipe_are_refused_as_one_run_twice(tmp_path):
    (tmp_path / "bench.toml").write_text(f'base = "{MICRO}"\n[model]\nmax_boxes = 100\n')
    rows = RANDOM + RANDOM.replace("random-0.5", "other-bench") + 'bench_recipe = "bench.toml"\n'
    path = write_grid(tmp_path, HEADER + rows)
    with pytest.raises(UserError) as info:
        load_grid(path)
    assert info.value.line() == f"{path}: " + refusal("random-0.5", "other-bench", 1)
