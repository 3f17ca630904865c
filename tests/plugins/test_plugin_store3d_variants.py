"""Every ablation variant of SToRe3D passes the conformance checks, not only the default one."""

from __future__ import annotations

import dataclasses

import pytest
from sparsekit_plugins.store3d import SToRe3DConfig, SToRe3DStrategy

from sparsekit.testing import CHECKS

VARIANTS = {
    "plan": {"variant": "plan"},
    "remove": {"buffer": "remove"},
    "images": {"prune": "images"},
    "objects": {"prune": "objects"},
    "all-queries": {"rel_loss_on": "all"},
}

KIT_CHECKS = ["restores_dense_layout", "keep_counts", "gradients_reach_scorers"]


def variant_strategy(keys: dict) -> type[SToRe3DStrategy]:
    """SToRe3D whose config defaults are the variant's keys (the kit builds default configs)."""
    fields = [(k, type(v), dataclasses.field(default=v)) for k, v in keys.items()]
    config = dataclasses.make_dataclass("VariantConfig", fields, bases=(SToRe3DConfig,))
    return type("VariantStrategy", (SToRe3DStrategy,), {"config_class": config})


@pytest.mark.filterwarnings("ignore:store3d variant 'plan'")
@pytest.mark.parametrize(
    "check", ["restores_dense_layout", "keep_counts", "gradients_reach_scorers"]
)
@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_variant_conforms(variant, check):
    CHECKS[check](variant_strategy(VARIANTS[variant]), 0.2)
