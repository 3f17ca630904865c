"""Random sparsity: tokens and queries kept uniformly at random at the scheduled ratios."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from sparsekit.sparsity import (
    ComposedStrategy,
    DetectorSpec,
    DropBuffer,
    RandomRouter,
    StoreBuffer,
    StreamPolicy,
)
from sparsekit.sparsity.plan import SparseConfig, plan_schedule


@dataclass
class RandomConfig(SparseConfig):
    """Random strategy keys.

    Attributes:
        buffer: `drop` removes the unkept items for good (random pruning, the paper's "Random"
            row); `store` keeps them aside and reactivates them before the final layer.

    Tokens and queries are both thinned, as the issue that specified this baseline asks; the
    paper's Random row looks token-only by its speed (1.14x, beside DynamicViT's 1.15x and
    ToC3D's 1.13x, where only SToRe3D gains from query sparsity). `queries.enabled = false`
    gives that row.
    """

    name: str = "random"
    buffer: Literal["drop", "store"] = "drop"


class RandomStrategy(ComposedStrategy):
    """Random keep of image tokens and object queries at the scheduled ratios (baseline)."""

    config_class = RandomConfig

    def __init__(self, config: RandomConfig, spec: DetectorSpec) -> None:
        super().__init__(config, spec)
        store = config.buffer == "store"
        for kind in ("backbone", "decoder"):
            if config.plan(kind).enabled:
                self.policies[kind] = StreamPolicy(
                    scorer=None,
                    router=RandomRouter(),
                    buffer=StoreBuffer() if store else DropBuffer(),
                    schedule=plan_schedule(config, spec, kind, reactivate=store),
                )
