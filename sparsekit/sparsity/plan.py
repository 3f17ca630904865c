"""Where and how much a strategy thins each stream, as recipe keys, and the schedules they make."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from sparsekit.sparsity.schedules import ExplicitSchedule, KeepSchedule, QuadraticSchedule, Warmup
from sparsekit.sparsity.site import DetectorSpec, SiteKind
from sparsekit.sparsity.strategy import StrategyConfig


@dataclass
class StreamPlan:
    """The sites of one stream and their keep ratios (a `[strategy.tokens]`-style table).

    Attributes:
        enabled: whether this stream is thinned at all.
        layers: 0-based site layers; empty takes the default of the stream's kind
            (`default_sites`).
        ratios: explicit keep ratio per site, as many as `layers`; empty uses SToRe3D's
            quadratic schedule at the strategy's `tkr`.
    """

    enabled: bool = True
    layers: list[int] = field(default_factory=list)
    ratios: list[float] = field(default_factory=list)

    def validate(self) -> None:
        if any(not 0.0 < r <= 1.0 for r in self.ratios):
            raise ValueError(
                f"ratios: {self.ratios} has a value outside (0, 1]; use ratios in (0, 1]"
            )
        if any(b > a for a, b in zip(self.ratios, self.ratios[1:], strict=False)):
            raise ValueError(
                f"ratios: {self.ratios} increases with depth; use non-increasing ratios"
            )
        if any(layer < 0 for layer in self.layers):
            raise ValueError(f"layers: {self.layers} has a negative layer; use 0-based indices")
        if any(b <= a for a, b in zip(self.layers, self.layers[1:], strict=False)):
            # ratios pair with layers in order: a repeated site would drop one of its ratios,
            # and an unsorted one would pair them with depth otherwise than written.
            raise ValueError(
                f"layers: {self.layers} is not strictly increasing; give each site once, in "
                f"order of depth, e.g. {sorted(set(self.layers))}"
            )
        if self.ratios and self.layers and len(self.ratios) != len(self.layers):
            raise ValueError(
                f"ratios: {len(self.ratios)} values for {len(self.layers)} layers; "
                "give one per layer"
            )


@dataclass
class SparseConfig(StrategyConfig):
    """Keys shared by strategies that thin tokens and queries at scheduled sites.

    Attributes:
        tokens: backbone token sites.
        queries: decoder query sites.
        warmup: `linear` moves keep ratios from dense to target over `warmup_steps`; `flat`
            applies the targets from the first step.
        warmup_steps: optimiser steps of the linear warm-up.
    """

    tokens: StreamPlan = field(default_factory=StreamPlan)
    queries: StreamPlan = field(default_factory=StreamPlan)
    warmup: Literal["linear", "flat"] = "flat"
    warmup_steps: int = 0

    def validate(self) -> None:
        super().validate()
        for key in ("tokens", "queries"):
            try:
                getattr(self, key).validate()
            except ValueError as err:
                raise ValueError(f"{key}.{err}") from None
        if self.warmup_steps < 0:
            raise ValueError(f"warmup_steps: {self.warmup_steps} is negative; use 0 or more")

    def plan(self, kind: SiteKind) -> StreamPlan:
        """The plan of one stream kind."""
        return self.tokens if kind == "backbone" else self.queries


def default_sites(spec: DetectorSpec, kind: SiteKind) -> list[int]:
    """Default site layers. Backbone: before the inner global blocks (neither block 0 nor the
    last) but the first of them, or before the one inner global block there is (the tiny
    preset's 2), else before the middle block; ViT-B's are 3, 5, 7, 9 (the supplement's table,
    `lkr_table`, uses 5, 7, 9). Decoder: before every layer but the first and the last."""
    if kind == "backbone":
        inner = [g for g in sorted(spec.global_layers) if g not in (0, spec.backbone_layers - 1)]
        return inner[1:] if len(inner) > 1 else inner or [spec.backbone_layers // 2]
    return list(range(1, spec.decoder_layers - 1)) or [0]


def check_ratio_count(key: str, plan: StreamPlan, layers: list[int], of: str) -> None:
    """Where `plan` gives keep ratios, one per site of `layers` (the plan's own, or the
    strategy's default sites); `of` says what the sites are sites of, e.g. "6 blocks"."""
    if plan.ratios and len(plan.ratios) != len(layers):
        where = f"{key}.layers" if plan.layers else "the default sites"
        raise ValueError(
            f"{key}.ratios: {len(plan.ratios)} values for the {len(layers)} sites {layers} "
            f"({where} of {of}); give one per site"
        )


def plan_schedule(
    config: SparseConfig, spec: DetectorSpec, kind: SiteKind, reactivate: bool
) -> KeepSchedule:
    """The keep schedule of one stream: explicit ratios, or quadratic in `config.tkr`.

    Args:
        config: the strategy's config.
        spec: the detector.
        kind: which stream.
        reactivate: whether stored items return before the final layer of the kind.
    """
    plan = config.plan(kind)
    num_layers = spec.layers(kind)
    layers = plan.layers or default_sites(spec, kind)
    key = "tokens" if kind == "backbone" else "queries"
    if any(layer >= num_layers for layer in layers):
        raise ValueError(
            f"{key}.layers: {layers} has a layer beyond the detector's {num_layers}; use 0 .. "
            f"{num_layers - 1}"
        )
    unit = "blocks" if kind == "backbone" else "decoder layers"
    check_ratio_count(key, plan, layers, f"{num_layers} {unit}")
    if plan.ratios:
        schedule: ExplicitSchedule | QuadraticSchedule = ExplicitSchedule(
            dict(zip(layers, plan.ratios, strict=True))
        )
    else:
        schedule = QuadraticSchedule(config.tkr, num_layers, tuple(layers))
    return KeepSchedule(
        schedule=schedule,
        warmup=Warmup(config.warmup, config.warmup_steps),
        reactivate_at=num_layers - 1 if reactivate else None,
    )
