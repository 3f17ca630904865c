"""Keep-ratio schedules: per-site targets over depth, and their warm-up over training."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal


@dataclass(frozen=True)
class ExplicitSchedule:
    """Keep ratios given site by site: `{layer: ratio}` with 0-based layer indices."""

    by_layer: dict[int, float]

    def ratios(self) -> dict[int, float]:
        return dict(sorted(self.by_layer.items()))


def quadratic_lkr(tkr: float, layer: int, num_layers: int) -> float:
    """SToRe3D's layer keep ratio `LKR_l = TKR + (1 - TKR)(1 - l/L)^2` for 1-based layer `l`."""
    return tkr + (1.0 - tkr) * (1.0 - layer / num_layers) ** 2


@dataclass(frozen=True)
class QuadraticSchedule:
    """SToRe3D's quadratic schedule at the given sites.

    The site before 0-based block `i` processes layer `l = i + 1`, so its ratio is
    `quadratic_lkr(tkr, i + 1, num_layers)`.
    """

    tkr: float
    num_layers: int
    layers: tuple[int, ...]

    def ratios(self) -> dict[int, float]:
        return {i: quadratic_lkr(self.tkr, i + 1, self.num_layers) for i in sorted(self.layers)}


@dataclass(frozen=True)
class GeometricSchedule:
    """DynamicViT's schedule: the k-th site (1-based) keeps `rho ** k` of the tokens."""

    rho: float
    layers: tuple[int, ...]

    def ratios(self) -> dict[int, float]:
        return {i: self.rho ** (k + 1) for k, i in enumerate(sorted(self.layers))}


@dataclass(frozen=True)
class Warmup:
    """How keep ratios move over training: `linear` from dense to target over `steps`, or `flat`."""

    kind: Literal["linear", "flat"] = "linear"
    steps: int = 0

    def progress(self, step: int | None) -> float:
        """Fraction of the way from dense (0) to the target (1) at an optimiser step.

        `None` means inference: the target.
        """
        if step is None or self.kind == "flat" or self.steps <= 0:
            return 1.0
        return min(1.0, max(0.0, step / self.steps))


@dataclass(frozen=True)
class KeepSchedule:
    """Targets per site, their warm-up, and where stored items are reactivated.

    Args:
        schedule: target keep ratio per site layer.
        warmup: how the targets are reached over training.
        reactivate_at: 0-based layer before which stored items return (None: never).
    """

    schedule: ExplicitSchedule | QuadraticSchedule | GeometricSchedule
    warmup: Warmup = field(default_factory=Warmup)
    reactivate_at: int | None = None

    def keep_ratio_at(self, layer: int, step: int | None = None) -> float | None:
        """Keep ratio to route to before `layer` (None: no routing there)."""
        target = self.schedule.ratios().get(layer)
        if target is None:
            return None
        return 1.0 - (1.0 - target) * self.warmup.progress(step)


def keep_count(ratio: float, total: int) -> int:
    """Items kept at `ratio` of a dense layout of `total`: `floor(ratio * total)`, at least 1."""
    # The small epsilon keeps ratios such as 0.3 * 10 from flooring to 2 by float error.
    return max(1, min(total, math.floor(ratio * total + 1e-9)))


def layer_fractions(
    ratios: dict[int, float],
    num_layers: int,
    reactivate_at: int | None = None,
    restore_each_block: bool = False,
) -> list[float]:
    """Fraction of the dense layout processed by each layer under a schedule.

    Routing only ever thins the stream (a ratio above the current fraction does nothing);
    reactivation restores it to 1; with `restore_each_block` (merge buffers) the stream is
    complete again after every block, so layers without a site process everything.
    """
    fractions, current = [], 1.0
    for layer in range(num_layers):
        if restore_each_block:
            current = 1.0
        if reactivate_at is not None and layer == reactivate_at:
            current = 1.0
        if layer in ratios:
            current = min(current, ratios[layer])
        fractions.append(current)
    return fractions


def mean_keep_ratio(
    ratios: dict[int, float],
    num_layers: int,
    reactivate_at: int | None = None,
    restore_each_block: bool = False,
) -> float:
    """MKR: the mean over layers of the fraction of tokens processed (see `layer_fractions`)."""
    fractions = layer_fractions(ratios, num_layers, reactivate_at, restore_each_block)
    return sum(fractions) / num_layers
