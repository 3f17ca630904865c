"""Malformed input on the command line: every case exits with 2 and one line naming the
field, before any work starts, and nothing already written is lost."""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "recipes" / "base" / "tiny.toml"


def recipe(tmp_path: Path, text: str = "") -> str:
    """A recipe over the tiny base with `text` on top."""
    path = tmp_path / "r.toml"
    path.write_text(f'base = "{TINY}"\n{text}', encoding="utf-8")
    return str(path)


def one_error_line(err: str) -> str:
    """The single `error:` line a user error prints (and nothing else)."""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert "Traceback" not in err
    return lines[0]


# --- recipe values --------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("override", "field"),
    [
        ("train.lr=nan", "train.lr"),
        ("train.lr=inf", "train.lr"),
        ("train.weight_decay=-inf", "train.weight_decay"),
        ("model.pc_range=[nan, -51.2, -5.0, 51.2, 51.2, 3.0]", "model.pc_range[0]"),
    ],
)
def test_a_non_finite_number_is_refused(cli, tmp_path, override, field):
    code, _, err = cli("check", recipe(tmp_path), "--set", override)
    assert code == 2
    assert f"{field}: got " in one_error_line(err) and "expected a finite number" in err


def test_an_integer_beyond_64_bits_is_refused(cli, tmp_path):
    code, _, err = cli("check", recipe(tmp_path), "--set", "train.steps=99999999999999999999")
    assert code == 2 and "train.steps: 99999999999999999999 does not fit" in one_error_line(err)


@pytest.mark.parametrize(
    ("override", "field"),
    [("model.image_size=[128]", "model.image_size"), ("data.augment.scale=[1.0]", "scale")],
)
def test_a_fixed_length_array_of_the_wrong_length_is_refused(cli, tmp_path, override, field):
    code, _, err = cli("check", recipe(tmp_path), "--set", override)
    assert code == 2
    assert f"{field}: got an array" in one_error_line(err) and "an array of 2 values" in err


@pytest.mark.parametrize(
    ("override", "field"),
    [("seed=-1", "seed"), ("seed=9223372036854775807", "seed"), ("data.seed=-3", "data.seed")],
)
def test_a_seed_outside_32_bits_is_refused_before_training(cli, tmp_path, override, field):
    out = tmp_path / "run"
    code, _, err = cli("train", recipe(tmp_path), "--out", str(out), "--set", override)
    assert code == 2 and f"{field}: " in one_error_line(err) and "outside [0, 4294967295]" in err
    assert not out.exists()


@pytest.mark.parametrize("key", ["threads", "workers"])
def test_absurd_thread_and_worker_counts_are_refused(cli, tmp_path, key):
    code, _, err = cli("check", recipe(tmp_path), "--set", f"train.{key}=100000000000")
    assert code == 2 and f"train.{key}: 100000000000 is too many" in one_error_line(err)
