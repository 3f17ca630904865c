"""A plugin author's journey from the README: what the kit feeds a strategy, and how a broken
plugin is reported by `sparsekit check-plugin` (one line or one check, the file and line that
raised, exit 1) rather than by a traceback or a wall of identical failures."""

from __future__ import annotations

import re
import textwrap
from pathlib import Path

from sparsekit.testing.conformance import SPEC, synthetic_streams

README = Path(__file__).resolve().parents[1] / "README.md"

HEADER = '''
from dataclasses import dataclass

import torch

from sparsekit.sparsity import ComposedStrategy, DropBuffer, Scores, StreamPolicy, TopKRouter
from sparsekit.sparsity.plan import SparseConfig, plan_schedule


class NormScorer(torch.nn.Module):
    """Parameter-free: the feature norm of each item."""

    def forward(self, stream, ctx, state):
        return Scores(score=stream.x.detach().norm(dim=-1))


class MaxLogitScorer(torch.nn.Module):
    """Parameter-free: each query's highest class logit, as the README's fields allow."""

    def forward(self, stream, ctx, state):
        return Scores(score=stream.fields["logits"].detach().amax(dim=-1))


@dataclass
class MineConfig(SparseConfig):
    name: str = "mine"
'''

LOGIT_STRATEGY = '''

class MineStrategy(ComposedStrategy):
    """Tokens by feature norm, queries by their best class logit."""

    config_class = MineConfig

    def __init__(self, config, spec):
        super().__init__(config, spec)
        for kind, scorer in (("backbone", NormScorer()), ("decoder", MaxLogitScorer())):
            self.policies[kind] = StreamPolicy(
                scorer=scorer,
                router=TopKRouter(),
                buffer=DropBuffer(),
                schedule=plan_schedule(config, spec, kind, reactivate=False),
            )


class NotAStrategy:
    """A class, but no Strategy."""
'''

RAISING_STRATEGY = '''

class MineStrategy(ComposedStrategy):
    """Its constructor raises."""

    config_class = MineConfig

    def __init__(self, config, spec):
        super().__init__(config, spec)
        raise RuntimeError("my strategy is broken")
'''


def install(root: Path, source: str, eps: dict[str, str]) -> Path:
    """What `pip install` of a package `mine_plugin` (distribution `sparsekit-mine`) leaves."""
    (root / "mine_plugin").mkdir(parents=True)
    (root / "mine_plugin" / "__init__.py").write_text(textwrap.dedent(source))
    info = root / "sparsekit_mine-1.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: sparsekit-mine\nVersion: 1.0\n")
    lines = "\n".join(f"{k} = {v}" for k, v in eps.items())
    (info / "entry_points.txt").write_text(f"[sparsekit.strategies]\n{lines}\n")
    return root


def error_lines(stderr: str) -> list[str]:
    """The non-empty lines of stderr."""
    return [line for line in stderr.splitlines() if line.strip()]


def test_the_kit_feeds_every_query_field_the_readme_names():
    """The README's `Stream` row lists the query fields a scorer may read; the kit has them."""
    row = next(line for line in README.read_text().splitlines() if line.startswith("| `Stream`"))
    documented = set(re.findall(r'`"(\w+)"`', row))
    tokens, queries = synthetic_streams(SPEC, 2, 0)
    assert set(tokens.fields) | set(queries.fields) == documented
    assert queries.fields["logits"].shape[:2] == (2, SPEC.num_queries)
    assert queries.fields["boxes"].shape == (2, SPEC.num_queries, 10)
    assert queries.fields["context"].shape == (2, SPEC.num_queries, SPEC.decoder_dim)


def test_a_query_scorer_reading_the_class_logits_conforms(tmp_path, cli_process):
    site = install(tmp_path / "site", HEADER + LOGIT_STRATEGY, {"mine": "mine_plugin:MineStrategy"})
    checked = cli_process("check-plugin", "mine", pythonpath=[site])
    assert checked.returncode == 0, checked.stdout + checked.stderr
    assert "mine: 12 passed, 0 failed" in checked.stdout


def test_a_plugin_that_does_not_load_fails_check_plugin_in_one_line(tmp_path, cli_process):
    eps = {
        "nomodule": "mine_missing:MineStrategy",
        "noattr": "mine_plugin:Nope",
        "notstrategy": "mine_plugin:NotAStrategy",
    }
    site = install(tmp_path / "site", HEADER + LOGIT_STRATEGY, eps)
    wanted = {
        "nomodule": "No module named 'mine_missing'",
        "noattr": "has no attribute 'Nope'",
        "notstrategy": "mine_plugin:NotAStrategy is not a sparsekit.sparsity.Strategy subclass",
    }
    for name, message in wanted.items():
        checked = cli_process("check-plugin", name, pythonpath=[site])
        assert checked.returncode == 1, (name, checked.stderr)
        (line,) = error_lines(checked.stderr)
        assert line.startswith("error: ") and "Traceback" not in checked.stderr
        assert f"strategy {name!r} from sparsekit-mine failed to load" in line and message in line


def test_an_unknown_name_stays_a_usage_error(cli):
    code, _, err = cli("check-plugin", "randon")
    assert code == 2
    (line,) = error_lines(err)
    assert "unknown strategy 'randon' (did you mean 'random'?)" in line


def test_a_strategy_whose_constructor_raises_fails_one_check_per_ratio(tmp_path, cli_process):
    site = install(
        tmp_path / "site", HEADER + RAISING_STRATEGY, {"mine": "mine_plugin:MineStrategy"}
    )
    checked = cli_process("check-plugin", "mine", pythonpath=[site])
    assert checked.returncode == 1 and "Traceback" not in checked.stderr
    failures = [line for line in checked.stdout.splitlines() if line.startswith("FAIL")]
    source = site / "mine_plugin" / "__init__.py"
    raised_at = next(
        i for i, line in enumerate(source.read_text().splitlines(), 1) if "raise Runtime" in line
    )
    assert failures == [
        f"FAIL builds (tkr {tkr}): RuntimeError: my strategy is broken "
        f"(raised at {source}:{raised_at})"
        for tkr in (0.5, 0.2)
    ]
    assert "mine: 0 passed, 2 failed" in checked.stdout


def test_a_strategy_whose_constructor_raises_is_one_line_where_a_recipe_names_it(
    tmp_path, cli_process
):
    """`train`, `eval` and `bench` build the strategy on the recipe's detector: a plugin that
    raises there is named with the file and line that raised, before any run folder exists."""
    site = install(
        tmp_path / "site", HEADER + RAISING_STRATEGY, {"mine": "mine_plugin:MineStrategy"}
    )
    micro = Path(__file__).resolve().parent / "grid" / "micro.toml"
    recipe = tmp_path / "mine.toml"
    recipe.write_text(f'base = "{micro}"\nname = "mine"\n\n[strategy]\nname = "mine"\n')
    source = site / "mine_plugin" / "__init__.py"
    raised_at = next(
        i for i, line in enumerate(source.read_text().splitlines(), 1) if "raise Runtime" in line
    )
    out = tmp_path / "run"
    trained = cli_process("train", str(recipe), "--out", str(out), pythonpath=[site])
    assert trained.returncode == 2 and "Traceback" not in trained.stderr
    (line,) = error_lines(trained.stderr)
    assert line == (
        f"error: {recipe}: strategy.name: strategy 'mine' failed to build on this detector: "
        f"RuntimeError: my strategy is broken (raised at {source}:{raised_at}); "
        "`sparsekit check-plugin mine` runs its conformance checks"
    )
    assert not out.exists()
