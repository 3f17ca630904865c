"""A plugin author's second journey from the README's "Write your own strategy": config keys of
one's own and the one-line errors their bad values give, the decoder's attention taps as a
strategy sees them in the real detector and in the conformance kit, and the mistakes a newcomer
makes in a config class or a constructor.

Plugins are installed as `pip install` would leave them (a package and a `.dist-info` with the
entry points) in a folder put on `sys.path`, and the commands run in-process."""

from __future__ import annotations

import re
import sys
import textwrap
from dataclasses import dataclass
from pathlib import Path

import pytest
import torch
from detector_rig import batch_for, small_config

from sparsekit import registry
from sparsekit.model.detector import Detector
from sparsekit.sparsity import (
    AttentionTaps,
    ComposedStrategy,
    DropBuffer,
    Scores,
    SparseConfig,
    StreamPolicy,
    TopKRouter,
    plan_schedule,
)
from sparsekit.testing import CHECKS
from sparsekit.testing.conformance import BATCH, SPEC, run_pass

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
MICRO = ROOT / "tests" / "grid" / "micro.toml"

HEADER = """
from dataclasses import dataclass
from typing import Literal

import torch

from sparsekit.sparsity import (ComposedStrategy, DropBuffer, Scores, SparseConfig,
                                StreamPolicy, TopKRouter, plan_schedule)


class FeatureNorm(torch.nn.Module):
    def forward(self, stream, ctx, state):
        return Scores(score=stream.x.detach().norm(dim=-1))


class TokenNorm(ComposedStrategy):
    \"\"\"Image tokens by feature norm; queries untouched.\"\"\"

    def __init__(self, config, spec):
        super().__init__(config, spec)
        self.policies["backbone"] = StreamPolicy(
            scorer=FeatureNorm(), router=TopKRouter(), buffer=DropBuffer(),
            schedule=plan_schedule(config, spec, "backbone", reactivate=False))
"""


@pytest.fixture
def site(tmp_path):
    """`install(package, source, entry_points)` makes a distribution `sparsekit-<package>`
    visible to the registry, as `pip install` would; everything is undone afterwards."""
    root = tmp_path / "site"
    root.mkdir()
    packages: list[str] = []

    def install(package: str, source: str, eps: dict[str, str]) -> Path:
        (root / package).mkdir()
        path = root / package / "__init__.py"
        path.write_text(textwrap.dedent(source))
        info = root / f"sparsekit_{package}-1.0.dist-info"
        info.mkdir()
        name = f"sparsekit-{package}"
        (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: 1.0\n")
        lines = "\n".join(f"{k} = {v}" for k, v in eps.items())
        (info / "entry_points.txt").write_text(f"[sparsekit.strategies]\n{lines}\n")
        packages.append(package)
        registry.discover.cache_clear()
        registry._load.cache_clear()
        return path

    sys.path.insert(0, str(root))
    try:
        yield install
    finally:
        sys.path.remove(str(root))
        for package in packages:
            sys.modules.pop(package, None)
        registry.discover.cache_clear()
        registry._load.cache_clear()


def recipe(tmp_path: Path, strategy: str, extra: str = "") -> Path:
    """The micro recipe swapped to `strategy` by its `[strategy] name` line (and `extra` keys)."""
    path = tmp_path / f"{strategy}.toml"
    path.write_text(f'base = "{MICRO}"\n\n[strategy]\nname = "{strategy}"\n{extra}')
    return path


def one_line(err: str) -> str:
    """The only non-empty line of stderr."""
    (line,) = [line for line in err.splitlines() if line.strip()]
    return line


def readme_example() -> str:
    """The README's `sparsekit_norm/__init__.py`, as written there."""
    text = README.read_text()
    section = text[text.index("## Write your own strategy") :]
    section = section[: section.index("\n## ", 1)]
    blocks = re.findall(r"```python\n(.*?)```", section, re.S)
    return next(b for b in blocks if "class NormStrategy" in b)


# -- Config keys of one's own: the README's convention gives one line naming file, key, value.


def test_the_readme_config_check_names_file_key_value_and_what_is_valid(tmp_path, site, cli):
    site("readme_norm", readme_example(), {"norm": "readme_norm:NormStrategy"})
    bad = recipe(tmp_path, "norm", "tau = -1.0\n")
    code, out, err = cli("check", str(bad))
    assert code == 2 and out == ""
    assert one_line(err) == f"error: {bad}: strategy.tau: -1.0 is not positive; use e.g. 1.0"
    good = recipe(tmp_path, "norm")
    code, _, err = cli("check", str(good), "--set", "strategy.tau=0")
    assert code == 2
    assert one_line(err) == (
        f"error: {good} (--set strategy.tau=0): strategy.tau: 0.0 is not positive; use e.g. 1.0"
    )
    code, out, _ = cli("check", str(good), "--set", "strategy.tau=0.5")
    assert code == 0 and "tau = 0.5" in out


MODE_PLUGIN = (
    HEADER
    + """

@dataclass
class ModeConfig(SparseConfig):
    name: str = "mode"
    mode: Literal["norm", "absmean"] = "norm"
    margin: float = 0.0

    def validate(self):
        super().validate()
        if self.margin < 0:
            raise ValueError("the margin must not be negative")


class ModeStrategy(TokenNorm):
    \"\"\"A Literal key and a check whose message names no key.\"\"\"

    config_class = ModeConfig
"""
)


def test_a_literal_key_and_a_keyless_check_message_read_as_the_readme_says(tmp_path, site, cli):
    """A `Literal` field lists its values; a `ValueError` whose message does not start with
    `KEY: ` is reported against the `[strategy]` table."""
    site("mode_plugin", MODE_PLUGIN, {"mode": "mode_plugin:ModeStrategy"})
    path = recipe(tmp_path, "mode", 'mode = "maxx"\n')
    code, _, err = cli("check", str(path))
    assert code == 2
    assert one_line(err) == (
        f"error: {path}: strategy.mode: got a string 'maxx'; expected one of 'norm', 'absmean'"
    )
    path = recipe(tmp_path, "mode", "margin = -1.0\n")
    code, _, err = cli("check", str(path))
    assert code == 2
    assert one_line(err) == f"error: {path}: strategy: the margin must not be negative"


# -- The decoder's attention taps, as the README documents them.


class QueryScorer(torch.nn.Module):
    """A learned linear score per query."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.proj = torch.nn.Linear(dim, 1)

    def forward(self, stream, ctx, state) -> Scores:
        return Scores(score=self.proj(stream.x.detach()).squeeze(-1))


@dataclass
class FocusConfig(SparseConfig):
    name: str = "focus"


class FocusStrategy(ComposedStrategy):
    """Queries by a linear scorer trained only towards how peaked each query's cross-attention
    is (its largest sample weight), from `ctx.attention` in `exit`; notes what each exit got."""

    config_class = FocusConfig
    wants_attention = True

    def __init__(self, config: FocusConfig, spec) -> None:
        super().__init__(config, spec)
        self.seen: list[tuple[str, int, AttentionTaps | None, int]] = []
        self.policies["decoder"] = StreamPolicy(
            scorer=QueryScorer(spec.dim("decoder")),
            router=TopKRouter(),
            buffer=DropBuffer(),
            schedule=plan_schedule(config, spec, "decoder", reactivate=False),
        )

    def exit(self, stream, ctx, state):
        self.seen.append((ctx.kind, ctx.layer, ctx.attention, stream.count))
        if ctx.kind == "decoder" and ctx.attention is not None:
            score = self.policies["decoder"].scorer(stream, ctx, state).score
            target = ctx.attention.weight.amax(-1)
            loss = torch.nn.functional.binary_cross_entropy_with_logits(score, target)
            state.add_loss("focus", loss)
        return super().exit(stream, ctx, state)


def test_the_detector_hands_each_decoder_exit_the_taps_of_its_active_queries_in_training():
    cfg = small_config()
    torch.manual_seed(0)
    spec = Detector(cfg).spec
    config = FocusConfig(tkr=0.5)
    config.validate()
    strategy = FocusStrategy(config, spec)
    detector = Detector(cfg, strategy).train()
    batch = batch_for(cfg)
    out = detector(batch, step=0, generator=torch.Generator().manual_seed(0))
    decoder = [(layer, taps, n) for kind, layer, taps, n in strategy.seen if kind == "decoder"]
    assert [layer for layer, _, _ in decoder] == list(range(spec.layers("decoder")))
    assert all(taps is None for kind, _, taps, _ in strategy.seen if kind == "backbone")
    counts = [n for _, _, n in decoder]
    assert counts[0] == spec.num_queries and min(counts) < spec.num_queries  # thinned sites
    for layer, taps, n in decoder:
        assert isinstance(taps, AttentionTaps), layer
        s = taps.view.shape[-1]
        assert taps.view.shape == (1, n, s) and taps.view.dtype == torch.int64
        assert taps.uv.shape == (1, n, s, 2) and taps.weight.shape == (1, n, s)
        assert bool(((taps.view >= 0) & (taps.view < cfg.views)).all())
        # A sample in a view slot that does not see its point lies off the map (weight 0).
        seen = taps.weight > 0
        assert bool((taps.uv.abs() <= 1).all(-1)[seen].all()) and bool(seen.any())
        sums = taps.weight.sum(-1)
        assert bool(((sums - 1).abs() < 1e-4).logical_or(sums.abs() < 1e-6).all())
        assert not taps.weight.requires_grad
    assert "focus" in out.state.losses
    # At inference no exit gets taps.
    strategy.seen.clear()
    with torch.no_grad():
        detector.eval()(batch)
    assert strategy.seen and all(taps is None for _, _, taps, _ in strategy.seen)


def test_the_kit_hands_a_wants_attention_strategy_taps_at_decoder_exits_in_training():
    """Before, the kit never set `ctx.attention`: a strategy's tap code never ran under
    `check-plugin`, and a scorer trained from the taps failed `gradients_reach_scorers`."""
    strategy = FocusStrategy(FocusConfig(tkr=0.5), SPEC)
    run_pass(strategy, training=True, identity=False)
    got = [(taps, n) for kind, _, taps, n in strategy.seen if kind == "decoder"]
    assert got and all(taps is not None for taps, _ in got)
    assert all(tuple(taps.weight.shape[:2]) == (BATCH, n) for taps, n in got)
    CHECKS["gradients_reach_scorers"](FocusStrategy, 0.5)


# -- A newcomer's mistakes: one line each, exit 2, no traceback.

CONSTRUCTOR_PLUGIN = (
    HEADER
    + """

@dataclass
class DeepConfig(SparseConfig):
    name: str = "deep"


class DeepStrategy(TokenNorm):
    \"\"\"Needs a deeper backbone than it gets.\"\"\"

    config_class = DeepConfig

    def __init__(self, config, spec):
        super().__init__(config, spec)
        if spec.layers("backbone") < 100:
            raise ValueError("needs at least 100 backbone layers")


class KeyedStrategy(TokenNorm):
    \"\"\"Refuses its keep ratio on this detector, naming the key.\"\"\"

    config_class = DeepConfig

    def __init__(self, config, spec):
        super().__init__(config, spec)
        if config.tkr < 0.9:
            raise ValueError(f"tkr: {config.tkr} is too low for this detector; use 0.9 or more")
"""
)


def test_a_keyed_value_error_from_the_constructor_is_one_line_naming_the_key(tmp_path, site, cli):
    """The constructor runs on the recipe's detector before any work (`sparsekit check` too):
    a `ValueError("KEY: ...")` there reads as a bad value of `[strategy] KEY`."""
    site("keyed_plugin", CONSTRUCTOR_PLUGIN, {"keyed": "keyed_plugin:KeyedStrategy"})
    path = recipe(tmp_path, "keyed", "tkr = 0.5\n")
    code, _, err = cli("check", str(path))
    assert code == 2
    assert one_line(err) == (
        f"error: {path}: strategy.tkr: 0.5 is too low for this detector; use 0.9 or more"
    )
    code, _, _ = cli("check", str(path), "--set", "strategy.tkr=0.95")
    assert code == 0


def test_a_keyless_value_error_from_the_constructor_names_the_strategy_table(tmp_path, site, cli):
    """Before: `strategy.needs at least 100 backbone layers: needs at least 100 backbone
    layers`, the text taken for a key."""
    site("deep_plugin", CONSTRUCTOR_PLUGIN, {"deep": "deep_plugin:DeepStrategy"})
    path = recipe(tmp_path, "deep")
    code, _, err = cli("check", str(path))
    assert code == 2
    assert one_line(err) == f"error: {path}: strategy: needs at least 100 backbone layers"


CONFIG_MISTAKES = (
    HEADER
    + """

class NotAConfig:  # neither a dataclass nor a StrategyConfig
    alpha: float = 1.0


class NoConfigStrategy(TokenNorm):
    \"\"\"Its config class is no config dataclass.\"\"\"

    config_class = NotAConfig


@dataclass
class BetaConfig(SparseConfig):
    name: str = "asserting"
    beta: float = 0.5

    def validate(self):
        super().validate()
        assert 0 < self.beta < 1, f"beta: {self.beta} must lie in (0, 1)"


class AssertingStrategy(TokenNorm):
    \"\"\"Its config check asserts instead of raising ValueError.\"\"\"

    config_class = BetaConfig
"""
)


def test_a_config_class_that_is_no_dataclass_is_one_line(tmp_path, site, cli):
    """Before, the registry loaded such a strategy and every command reading the recipe ended
    in a traceback from `dataclasses.fields`."""
    site("cfg_plugin", CONFIG_MISTAKES, {"noconfig": "cfg_plugin:NoConfigStrategy"})
    path = recipe(tmp_path, "noconfig")
    code, _, err = cli("check", str(path))
    assert code == 2
    line = one_line(err)
    assert line.startswith(f"error: {path}: strategy.name: strategy 'noconfig' ")
    assert "NotAConfig" in line and "dataclass" in line


def test_a_config_check_that_asserts_is_one_line(tmp_path, site, cli):
    """Before: only a ValueError from `validate()` was one line; an assert was a traceback."""
    site("cfg2_plugin", CONFIG_MISTAKES, {"asserting": "cfg2_plugin:AssertingStrategy"})
    path = recipe(tmp_path, "asserting", "beta = 2.0\n")
    code, _, err = cli("check", str(path))
    assert code == 2
    line = one_line(err)
    assert line.startswith(f"error: {path}: strategy") and "2.0 must lie in (0, 1)" in line


UNDECORATED = (
    HEADER
    + """

class LooseConfig(SparseConfig):  # @dataclass forgotten: alpha is no field
    name: str = "loose"
    alpha: float = 1.0


class LooseStrategy(TokenNorm):
    config_class = LooseConfig
"""
)


def test_a_config_subclass_without_its_dataclass_decorator_is_named(tmp_path, site, cli):
    """Before, it loaded, and `alpha = 2.0` was refused as an unknown key, the valid keys
    listed without it."""
    site("loose_plugin", UNDECORATED, {"loose": "loose_plugin:LooseStrategy"})
    code, _, err = cli("check", str(recipe(tmp_path, "loose", "alpha = 2.0\n")))
    assert code == 2
    assert one_line(err).endswith(
        "failed to load: LooseStrategy.config_class LooseConfig is not decorated with "
        "@dataclass, so alpha is no recipe key"
    )


BROKEN_CHECK = (
    HEADER
    + """

@dataclass
class BrokenConfig(SparseConfig):
    name: str = "broken"
    margin: float = 0.0

    def validate(self):
        super().validate()
        if len(self.margin) > 3:  # a bug: a float has no length
            raise ValueError("margin: too long")


class BrokenStrategy(TokenNorm):
    config_class = BrokenConfig


@dataclass
class ColonConfig(SparseConfig):
    name: str = "colon"

    def validate(self):
        super().validate()
        raise ValueError("this detector needs two things: a wider ViT and more queries")


class ColonStrategy(TokenNorm):
    config_class = ColonConfig
"""
)


def test_a_check_that_breaks_or_speaks_in_sentences_is_still_one_line(tmp_path, site, cli):
    """A `validate()` that raises something other than a check's error is one line naming
    where it broke; a message whose text before `: ` is a sentence, not a key, is reported
    against `strategy` whole."""
    site("broken_plugin", BROKEN_CHECK, {"broken": "broken_plugin:BrokenStrategy",
                                          "colon": "broken_plugin:ColonStrategy"})  # fmt: skip
    path = recipe(tmp_path, "broken")
    code, _, err = cli("check", str(path))
    line = one_line(err)
    assert code == 2 and line.startswith(
        f"error: {path}: strategy: validate() failed: TypeError: object of type 'float' has "
        "no len() (raised at "
    )
    path = recipe(tmp_path, "colon")
    code, _, err = cli("check", str(path))
    assert code == 2 and one_line(err) == (
        f"error: {path}: strategy: this detector needs two things: a wider ViT and more queries"
    )


FORGOT_SUPER = (
    HEADER
    + """

class NoSuperScorer(torch.nn.Module):
    def __init__(self):
        self.proj = torch.nn.Linear(4, 1)  # before super().__init__(): torch refuses


@dataclass
class ForgetfulConfig(SparseConfig):
    name: str = "forgetful"


class ForgetfulStrategy(TokenNorm):
    config_class = ForgetfulConfig

    def __init__(self, config, spec):
        super().__init__(config, spec)
        self.extra = NoSuperScorer()
"""
)


def test_a_plugin_error_that_torch_raises_names_the_plugins_line(tmp_path, site, cli):
    """Before: `(raised at .../torch/nn/modules/module.py:NNNN)`, a line of torch's that says
    nothing of which line of the plugin called it."""
    path = site(
        "forgetful_plugin", FORGOT_SUPER, {"forgetful": "forgetful_plugin:ForgetfulStrategy"}
    )
    line_no = next(
        i for i, text in enumerate(path.read_text().splitlines(), 1) if "self.proj" in text
    )
    code, _, err = cli("check", str(recipe(tmp_path, "forgetful")))
    assert code == 2
    assert f"(raised at {path}:{line_no})" in one_line(err)
