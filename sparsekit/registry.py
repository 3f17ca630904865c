"""The strategy registry: plugins found through the `sparsekit.strategies` entry-point group.

Discovery (reading entry points) is separate from loading (importing a plugin), results are
sorted by name for determinism, and both are cached once per process. Built-in strategies are
declared in sparsekit's own `pyproject.toml` exactly as a third party declares its own.
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import importlib.metadata as md
import inspect
from dataclasses import dataclass

from sparsekit.errors import PluginError
from sparsekit.sparsity.strategy import Strategy, StrategyConfig

GROUP = "sparsekit.strategies"


@dataclass(frozen=True)
class PluginEntry:
    """A discovered (not yet imported) strategy plugin."""

    name: str
    value: str
    distribution: str
    version: str
    conflict: str = ""  # another distribution's entry point of the same name (then unusable)

    @property
    def module(self) -> str:
        """The module the entry point names."""
        return self.value.split(":")[0].strip()


@dataclass(frozen=True)
class PluginInfo:
    """A plugin after loading: its class, or the error that kept it from loading."""

    entry: PluginEntry
    strategy: type[Strategy] | None
    error: str | None

    @property
    def summary(self) -> str:
        """First line of the strategy's docstring, or the load error."""
        if self.strategy is None:
            return f"failed to load: {self.error}"
        doc = (self.strategy.__doc__ or "").strip()
        return doc.splitlines()[0] if doc else ""

    def as_dict(self) -> dict[str, str | None]:
        return {
            "name": self.entry.name,
            "module": self.entry.module,
            "distribution": self.entry.distribution,
            "version": self.entry.version,
            "summary": self.summary,
            "error": self.error,
        }


@functools.cache
def discover() -> tuple[PluginEntry, ...]:
    """Every entry point in the group, sorted by name. Two of one name from different sources
    are one entry that fails to load, naming both: the other strategies stay usable."""
    seen: dict[str, PluginEntry] = {}
    for dist in md.distributions():
        dist_name = dist.metadata["Name"] or "?"
        for ep in dist.entry_points:
            if ep.group != GROUP:
                continue
            entry = PluginEntry(ep.name, ep.value, dist_name, dist.version or "")
            other = seen.get(ep.name)
            # The same distribution can be visible twice (an editable install's metadata
            # beside its source tree); only a real clash of two sources is an error.
            if other is not None and (other.distribution, other.value) != (
                entry.distribution,
                entry.value,
            ):
                seen[ep.name] = dataclasses.replace(
                    other,
                    conflict=f"two plugins are named {ep.name!r}: {other.value} (from "
                    f"{other.distribution}) and {entry.value} (from {entry.distribution}); "
                    "rename one entry point",
                )
                continue
            seen.setdefault(ep.name, entry)
    return tuple(seen[name] for name in sorted(seen))


def names() -> list[str]:
    """Names of the discovered strategies, sorted."""
    return [e.name for e in discover()]


@functools.cache
def _load(entry: PluginEntry) -> PluginInfo:
    if entry.conflict:
        return PluginInfo(entry, None, entry.conflict)
    point = md.EntryPoint(entry.name, entry.value, GROUP)
    if point.pattern.match(entry.value) is None:  # load() would fail on None.group
        return PluginInfo(
            entry, None, f"entry point value {entry.value!r} is not 'package.module:Class'"
        )
    try:
        obj = point.load()
    except (Exception, SystemExit) as err:  # a broken plugin must not take the others down
        return PluginInfo(entry, None, f"{type(err).__name__}: {err}")
    if not (isinstance(obj, type) and issubclass(obj, Strategy)):
        return PluginInfo(
            entry, None, f"{entry.value} is not a sparsekit.sparsity.Strategy subclass"
        )
    problem = config_class_problem(obj)
    return PluginInfo(entry, None if problem else obj, problem)


def config_class_problem(strategy: type[Strategy]) -> str | None:
    """What is wrong with a strategy's `config_class` (None: nothing): it must be a dataclass
    subclass of `StrategyConfig`, and one decorated itself, or the keys it declares are none
    of the recipe's (a subclass of a dataclass is one without the decorator, fields unchanged).
    """
    config = getattr(strategy, "config_class", None)
    name = f"{strategy.__name__}.config_class {getattr(config, '__name__', repr(config))}"
    if not (isinstance(config, type) and issubclass(config, StrategyConfig)):
        return (
            f"{name} is not a @dataclass subclass of sparsekit.sparsity.StrategyConfig "
            "(SparseConfig, for the shared keys)"
        )
    fields = {f.name for f in dataclasses.fields(config)}
    declared = [
        key
        for key, kind in inspect.get_annotations(config).items()
        if "ClassVar" not in str(kind) and key not in fields
    ]
    if not dataclasses.is_dataclass(config) or declared:
        verb = "is no recipe key" if len(declared) == 1 else "are no recipe keys"
        keys = f", so {', '.join(declared)} {verb}" if declared else ""
        return f"{name} is not decorated with @dataclass{keys}"
    return None


def describe() -> list[PluginInfo]:
    """Every plugin, loaded (or with its load error), sorted by name."""
    return [_load(e) for e in discover()]


def get(name: str) -> type[Strategy]:
    """The strategy class registered as `name`."""
    entries = {e.name: e for e in discover()}
    if name not in entries:
        near = difflib.get_close_matches(name, list(entries), n=1)
        hint = f" (did you mean {near[0]!r}?)" if near else ""
        valid = ", ".join(entries) or "none"
        raise PluginError(
            f"unknown strategy {name!r}{hint}; registered: {valid}", key="strategy.name"
        )
    info = _load(entries[name])
    if info.strategy is None:
        raise PluginError(
            f"strategy {name!r} from {info.entry.distribution} failed to load: {info.error}",
            key="strategy.name",
        )
    return info.strategy
