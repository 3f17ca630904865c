"""A third-party strategy, installed beside sparsekit, is a full citizen; broken ones are named."""

import json
import textwrap
from pathlib import Path

import pytest

from sparsekit import registry

MICRO = Path(__file__).resolve().parent / "grid" / "micro.toml"

PLUGIN = '''
"""A third-party strategy: keeps the queries with the largest norm."""
from dataclasses import dataclass

import torch

from sparsekit.sparsity import (ComposedStrategy, KeepSchedule, QuadraticSchedule, Scores,
                                StoreBuffer, StreamPolicy, StrategyConfig, GumbelTopKRouter)


class NormScorer(torch.nn.Module):
    def __init__(self, dim):
        super().__init__()
        self.proj = torch.nn.Linear(dim, 1)

    def forward(self, stream, ctx, state):
        return Scores(score=self.proj(stream.x).squeeze(-1))


@dataclass
class NormConfig(StrategyConfig):
    name: str = "norm"
    tkr: float = 0.5


class NormStrategy(ComposedStrategy):
    """Keeps the queries a learned linear scorer ranks highest."""

    config_class = NormConfig

    def __init__(self, config, spec):
        super().__init__(config, spec)
        last = spec.decoder_layers - 1
        schedule = QuadraticSchedule(config.tkr, spec.decoder_layers, (1,))
        self.policies["decoder"] = StreamPolicy(
            NormScorer(spec.decoder_dim), GumbelTopKRouter(), StoreBuffer(),
            KeepSchedule(schedule, reactivate_at=last))
'''


def install_fake_distribution(root: Path, dist: str, package: str, source: str, eps: dict) -> Path:
    """What `pip install` leaves behind: the package and a .dist-info with entry points."""
    (root / package).mkdir(parents=True)
    (root / package / "__init__.py").write_text(textwrap.dedent(source))
    info = root / f"{dist.replace('-', '_')}-1.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {dist}\nVersion: 1.0\n")
    lines = "\n".join(f"{k} = {v}" for k, v in eps.items())
    (info / "entry_points.txt").write_text(f"[sparsekit.strategies]\n{lines}\n")
    return root


def test_builtin_strategies_are_listed_with_their_distribution(cli):
    code, out, _ = cli("plugins", "--json")
    items = {p["name"]: p for p in json.loads(out)}
    assert code == 0 and {"dense", "random"} <= set(items)
    for name in ("dense", "random"):
        assert items[name]["distribution"] == "sparsekit"
        assert items[name]["module"] == f"sparsekit_plugins.{name}"
        assert items[name]["summary"] and items[name]["error"] is None


def test_discovery_is_sorted_and_cached():
    assert registry.names() == sorted(registry.names())
    assert registry.discover() is registry.discover()


def test_third_party_plugin_is_listed_checked_and_usable_in_a_recipe(tmp_path, cli_process):
    site = install_fake_distribution(
        tmp_path / "site",
        "sparsekit-norm",
        "norm_plugin",
        PLUGIN,
        {"norm": "norm_plugin:NormStrategy"},
    )
    listed = cli_process("plugins", "--json", pythonpath=[site])
    entry = {p["name"]: p for p in json.loads(listed.stdout)}["norm"]
    assert entry["distribution"] == "sparsekit-norm" and entry["error"] is None
    checked = cli_process("check-plugin", "norm", pythonpath=[site])
    assert checked.returncode == 0, checked.stdout + checked.stderr
    assert "12 passed, 0 failed" in checked.stdout
    recipe = tmp_path / "r.toml"
    recipe.write_text('[strategy]\nname = "norm"\ntkr = 0.3\n')
    resolved = cli_process("check", str(recipe), pythonpath=[site])
    assert resolved.returncode == 0 and 'name = "norm"' in resolved.stdout


def test_broken_plugin_is_reported_and_the_others_keep_working(tmp_path, cli_process):
    site = install_fake_distribution(
        tmp_path / "site",
        "sparsekit-broken",
        "broken_plugin",
        "raise ImportError('needs libfoo')",
        {"broken": "broken_plugin:Strategy"},
    )
    listed = cli_process("plugins", "--json", pythonpath=[site])
    items = {p["name"]: p for p in json.loads(listed.stdout)}
    assert "needs libfoo" in items["broken"]["error"]
    assert items["broken"]["distribution"] == "sparsekit-broken"
    assert items["random"]["error"] is None
    recipe = tmp_path / "r.toml"
    recipe.write_text('[strategy]\nname = "broken"\n')
    used = cli_process("check", str(recipe), pythonpath=[site])
    assert used.returncode == 2
    assert "from sparsekit-broken failed to load: ImportError: needs libfoo" in used.stderr
    assert "Traceback" not in used.stderr


@pytest.mark.parametrize(
    ("source", "value", "error"),
    [
        # A plugin that exits while it is imported is a plugin that failed to load.
        ("import sys\nsys.exit(3)", "exiting_plugin:Strategy", "SystemExit: 3"),
        (
            "",
            "exiting_plugin:",
            "entry point value 'exiting_plugin:' is not 'package.module:Class'",
        ),
    ],
)
def test_a_plugin_that_exits_on_import_or_names_no_class_is_reported(
    tmp_path, cli_process, source, value, error
):
    site = install_fake_distribution(
        tmp_path / "site", "sparsekit-exiting", "exiting_plugin", source, {"exiting": value}
    )
    listed = cli_process("plugins", "--json", pythonpath=[site])
    items = {p["name"]: p for p in json.loads(listed.stdout)}
    assert listed.returncode == 0 and items["exiting"]["error"] == error
    checked = cli_process("check-plugin", "exiting", pythonpath=[site])
    assert checked.returncode == 1 and error in checked.stderr
    assert "Traceback" not in checked.stderr


def test_two_plugins_with_one_name_is_an_error_naming_both(tmp_path, cli_process):
    """The clashing name fails to load, naming both sources; the other strategies stay usable
    (before, every command that read the registry, `plugins` included, exited 2)."""
    site = install_fake_distribution(
        tmp_path / "site",
        "sparsekit-clash",
        "clash_plugin",
        PLUGIN,
        {"random": "clash_plugin:NormStrategy"},
    )
    both = (
        "two plugins are named 'random': sparsekit_plugins.random:RandomStrategy (from "
        "sparsekit) and clash_plugin:NormStrategy (from sparsekit-clash); rename one entry point"
    )
    listed = cli_process("plugins", pythonpath=[site])
    assert listed.returncode == 0 and f"failed to load: {both}" in listed.stdout
    assert "dense" in listed.stdout
    swapped = tmp_path / "random.toml"
    swapped.write_text(f'base = "{MICRO}"\n\n[strategy]\nname = "random"\n')
    refused = cli_process("check", str(swapped), pythonpath=[site])
    assert refused.returncode == 2 and both in refused.stderr
    assert cli_process("check", str(MICRO), pythonpath=[site]).returncode == 0


@pytest.mark.parametrize("name", ["dense", "random"])
def test_get_returns_the_strategy_class(name):
    assert registry.get(name).__module__ == f"sparsekit_plugins.{name}"


def test_the_readme_plugin_example_installs_and_conforms(tmp_path, cli_process):
    """The README's 'write your own strategy' section, built by pip as a package of its own."""
    import re
    import subprocess
    import sys

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    blocks = re.findall(r"```(\w+)\n(.*?)```", readme, re.S)
    project = next(b for lang, b in blocks if lang == "toml" and "sparsekit-norm" in b)
    code = next(b for lang, b in blocks if lang == "python" and "NormStrategy" in b)
    pkg = tmp_path / "pkg"
    (pkg / "sparsekit_norm").mkdir(parents=True)
    assert "[build-system]" in project  # builds offline with the environment's setuptools
    (pkg / "pyproject.toml").write_text(
        project.replace('dependencies = ["sparsekit"]', "dependencies = []")
    )
    (pkg / "sparsekit_norm" / "__init__.py").write_text(code)
    site = tmp_path / "site"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "install",
            "--quiet",
            "--no-deps",
            "--no-build-isolation",
            "--target",
            str(site),
            str(pkg),
        ],
        check=True,
        capture_output=True,
    )
    checked = cli_process("check-plugin", "norm", pythonpath=[site])
    assert checked.returncode == 0, checked.stdout + checked.stderr
    assert "norm: 12 passed, 0 failed" in checked.stdout
