"""`sparsekit viz` end to end on a minuscule run folder built by hand, and its bad input."""

from __future__ import annotations

from pathlib import Path

import cv2
import pytest
import torch
from viz_builders import micro_run

from sparsekit.viz.capture import open_run

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A run folder as `sparsekit train` leaves it: the resolved recipe and `final.pt`."""
    return micro_run(tmp_path_factory.mktemp("viz"))


@pytest.fixture(scope="module")
def pictures(run_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[int, Path]:
    """`sparsekit viz` on the run's second validation frame (the first one fills the memory)."""
    from sparsekit.cli import main

    out = tmp_path_factory.mktemp("viz-out")
    # A model this small runs faster on one thread than split over several.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        code = main(["viz", str(run_dir), "--sample", "1", "--out", str(out)])
    finally:
        torch.set_num_threads(threads)
    return code, out


def test_viz_writes_one_page_per_token_stage_and_the_bev(pictures):
    code, out = pictures
    assert code == 0
    assert sorted(p.name for p in out.iterdir()) == [
        "bev.png",
        "tokens_stage1_backbone.0.png",
        "tokens_stage2_backbone.1.png",
        "tokens_stage3_backbone.3.png",
    ]


def test_token_pages_are_images_of_two_rows_of_three_upscaled_views(pictures):
    _, out = pictures
    # Views of 64 x 192 are upscaled 4 times (to at least 600 wide), under a 52-pixel header,
    # 4 pixels apart.
    for page in out.glob("tokens_*.png"):
        image = cv2.imread(str(page))
        assert image is not None and image.shape == (52 + 2 * 256 + 4, 3 * 768 + 2 * 4, 3)


def test_the_bev_is_an_image_with_a_panel_per_query_stage(pictures):
    _, out = pictures
    image = cv2.imread(str(out / "bev.png"))
    assert image is not None and image.shape == (562, 3 * 450, 3)


def test_a_missing_run_folder_is_a_user_error(cli, tmp_path):
    code, _, err = cli("viz", str(tmp_path / "nope"), "--sample", "0", "--out", str(tmp_path))
    assert code == 2 and "run folder not found" in err and err.count("\n") == 1


def test_a_file_given_as_run_folder_is_named_as_a_file(cli, tmp_path):
    given = tmp_path / "final.pt"
    given.write_bytes(b"")
    code, _, err = cli("viz", str(given), "--sample", "0", "--out", str(tmp_path / "o"))
    assert code == 2 and "is a file, not a run folder" in err and str(given) in err
    assert err.count("\n") == 1


def test_a_run_folder_without_checkpoint_is_a_user_error(cli, run_dir, tmp_path):
    (tmp_path / "recipe.toml").write_text((run_dir / "recipe.toml").read_text())
    code, _, err = cli("viz", str(tmp_path), "--sample", "0", "--out", str(tmp_path / "o"))
    assert code == 2 and "final.pt or last.pt" in err and err.count("\n") == 1


def test_a_corrupt_checkpoint_is_a_user_error(cli, run_dir, tmp_path):
    (tmp_path / "recipe.toml").write_text((run_dir / "recipe.toml").read_text())
    (tmp_path / "final.pt").write_bytes(b"not a checkpoint")
    code, _, err = cli("viz", str(tmp_path), "--sample", "0", "--out", str(tmp_path / "o"))
    assert code == 2 and "cannot read checkpoint" in err and err.count("\n") == 1


def test_a_sample_beyond_the_split_is_a_user_error(cli, run_dir, tmp_path):
    code, _, err = cli("viz", str(run_dir), "--sample", "2", "--out", str(tmp_path))
    assert code == 2 and "outside the validation split of 2 samples" in err
    assert err.count("\n") == 1


def test_last_pt_is_used_when_there_is_no_final_pt(run_dir, tmp_path):
    (tmp_path / "recipe.toml").write_text((run_dir / "recipe.toml").read_text())
    (tmp_path / "last.pt").write_bytes((run_dir / "final.pt").read_bytes())
    assert open_run(tmp_path)[1] == tmp_path / "last.pt"


def test_a_dense_runs_titles_name_no_keep_ratio_and_count_predictions_in_words(
    tmp_path, cli, monkeypatch
):
    import sparsekit.viz.figures as figures

    run = micro_run(tmp_path, name="viz-dense", strategy="dense")
    titles = []
    real = figures.write_bev

    def write_bev(path, panels, scene, title):
        titles.append(title)
        return real(path, panels, scene, title)

    monkeypatch.setattr(figures, "write_bev", write_bev)
    code, _, _ = cli("viz", str(run), "--sample", "0", "--out", str(tmp_path / "v"), "--score", "1")
    assert code == 0
    heading, counts = titles[0].split("\n")
    assert heading.startswith("viz-dense (dense) - sample 0: ")
    assert counts.startswith("0 predictions with score >= 1, ")
