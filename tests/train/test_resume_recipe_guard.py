"""`train --resume` continues the run its folder holds: a recipe that would compute differently
from the folder's recipe.toml is refused as one line before any work, and one that differs only
in keys of `RESUMABLE_KEYS` (or not at all) resumes exactly."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import torch

from sparsekit.recipe import load_recipe
from sparsekit.train.loop import LAST, Trainer, train
from sparsekit.train.same_run import RESUMABLE_KEYS, first_difference

MICRO = Path(__file__).with_name("micro.toml")


class Killed(BaseException):
    """Stands for a kill after the run's second step (and its checkpoint)."""


@pytest.fixture(scope="module")
def killed(cache, tmp_path_factory) -> Path:
    """The micro run (4 steps, a checkpoint every 2) killed at its third step: recipe.toml,
    metrics.jsonl and last.pt at step 2."""
    run = tmp_path_factory.mktemp("killed") / "run"
    step = Trainer.step

    def dies_at_the_third_step(self: Trainer, batch):
        if self.position.step == 2:
            raise Killed
        return step(self, batch)

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(Trainer, "step", dies_at_the_third_step)
        with pytest.raises(Killed):
            train(load_recipe(MICRO), run)
    assert torch.load(run / LAST, weights_only=True)["position"]["step"] == 2
    return run


@pytest.fixture(scope="module")
def straight(cache, tmp_path_factory) -> dict[str, torch.Tensor]:
    """The final weights of the micro run trained without a kill."""
    final = train(load_recipe(MICRO), tmp_path_factory.mktemp("straight"))
    return torch.load(final, weights_only=True)["model"]


@pytest.fixture
def run(killed, tmp_path) -> Path:
    """A copy of the killed run to resume."""
    return Path(shutil.copytree(killed, tmp_path / "run"))


def contents(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def resume(cli, run: Path, *sets: str) -> tuple[int, str]:
    code, _, err = cli(
        "train", str(MICRO), "--out", str(run), "--resume", *[a for s in sets for a in ("--set", s)]
    )
    return code, err


def one_error_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    return lines[0]


def same_weights(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_resuming_with_the_identical_recipe_continues_exactly(cli, run, straight):
    code, err = resume(cli, run)
    assert code == 0, err
    assert same_weights(torch.load(run / "final.pt", weights_only=True)["model"], straight)


def test_resuming_with_changed_logging_checkpoint_stopping_and_label_keys_continues_exactly(
    cli, run, straight
):
    sets = ("train.log_every=3", "train.checkpoint_every=1", "train.max_minutes=60", "name=again")
    code, err = resume(cli, run, *sets)
    assert code == 0, err
    assert same_weights(torch.load(run / "final.pt", weights_only=True)["model"], straight)
    stored = load_recipe(run / "recipe.toml")  # the resumed run's recipe, as it now ran
    assert (stored.name, stored.train.log_every, stored.train.max_minutes) == ("again", 3, 60.0)


def test_resuming_with_another_thread_count_finishes_the_run(cli, run):
    threads = torch.get_num_threads()
    try:
        code, err = resume(cli, run, "train.threads=1")
    finally:
        torch.set_num_threads(threads)  # the other tests compare weights at the default
    assert code == 0, err
    assert torch.load(run / LAST, weights_only=True)["position"]["step"] == 4
    assert load_recipe(run / "recipe.toml").train.threads == 1


@pytest.mark.parametrize(
    ("override", "key", "was", "now"),
    [
        ("model.decoder.num_init_queries=30", "model.decoder.num_init_queries", "20", "30"),
        ("data.train_scenes=3", "data.train_scenes", "2", "3"),
        ('strategy.name="random"', "strategy.name", '"dense"', '"random"'),
        ("train.lr=1e-3", "train.lr", "0.0004", "0.001"),
        ("train.bf16=true", "train.bf16", "false", "true"),
        ("seed=1", "seed", "0", "1"),
    ],
)
def test_resuming_with_a_changed_recipe_is_refused_naming_the_key_and_both_values(
    cli, run, override, key, was, now
):
    before = contents(run)
    code, err = resume(cli, run, override)
    line = one_error_line(err)
    assert code == 2
    assert line.startswith(
        f"error: {run / 'recipe.toml'}: {key}: the run was started with {was}, this recipe has "
        f"{now}; --resume continues the same run, so a changed recipe needs a new --out"
    )
    assert contents(run) == before


def test_resuming_with_more_steps_is_refused_as_the_cosine_spans_them(cli, run):
    before = contents(run)
    code, err = resume(cli, run, "train.steps=8")
    line = one_error_line(err)
    assert code == 2
    assert line.startswith(
        f"error: {run / 'recipe.toml'}: train.steps: the run was started with 4, this recipe has "
        "8 (the learning-rate cosine decays over train.steps"
    )
    assert "a changed recipe needs a new --out" in line
    assert contents(run) == before


def test_resuming_with_other_dataloader_workers_is_refused(cli, run):
    code, err = resume(cli, run, "train.workers=1")
    line = one_error_line(err)
    assert code == 2 and ": train.workers: the run was started with 0, this recipe has 1" in line
    assert "seed the augmentation themselves" in line


def test_the_refusal_names_every_key_a_resume_may_change(cli, run):
    _, err = resume(cli, run, "train.lr=1e-3")
    assert one_error_line(err).endswith(
        f"(a resume may change only {', '.join(sorted(RESUMABLE_KEYS))})"
    )


def test_an_unreadable_stored_recipe_is_named_and_kept(cli, run):
    (run / "recipe.toml").write_text("name = \n")
    before = contents(run)
    code, err = resume(cli, run)
    assert code == 2
    assert one_error_line(err).startswith(
        f"error: {run / 'recipe.toml'}: cannot read the recipe this run was started with "
        "(TOMLDecodeError); restore it to resume the run, or give a new --out"
    )
    assert contents(run) == before


def test_a_key_only_one_recipe_sets_is_a_difference():
    stored = {"seed": 0, "strategy": {"name": "random", "buffer": "drop"}}
    assert first_difference(stored, {"seed": 0, "strategy": {"name": "random"}}) == (
        "strategy.buffer"
    )
    assert first_difference({"seed": 0}, {"seed": 0, "extra": {"key": 1}}) == "extra.key"


def test_keys_a_resume_may_change_are_no_difference():
    stored = {"name": "a", "train": {"steps": 4, "threads": 0, "init": "/x.pt"}}
    new = {"name": "b", "train": {"steps": 4, "threads": 2, "init": "/moved/x.pt"}}
    assert first_difference(stored, new) is None
