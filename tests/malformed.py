"""Helpers of the malformed-input audits: recipes over the tiny base, and the one error line."""

from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "recipes" / "base" / "tiny.toml"
MICRO = ROOT / "tests" / "grid" / "micro.toml"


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
