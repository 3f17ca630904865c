"""ViTConfig presets follow the paper's supplement; bad values fail naming the key."""

import pytest

from sparsekit.model.vit import PRESETS, SparseViT, ViTConfig


def test_vit_b_preset_matches_the_paper_supplement():
    c = ViTConfig.preset("vit-b")
    assert (c.dim, c.depth, c.heads, c.window, c.patch) == (768, 12, 12, 14, 16)
    assert [i + 1 for i in c.global_layers] == [2, 4, 6, 8, 10, 12]
    assert c.mlp_hidden == 2048  # EVA-02's SwiGLU width


def test_vit_l_preset_matches_the_paper_supplement():
    c = ViTConfig.preset("vit-l")
    assert (c.dim, c.depth, c.heads, c.window) == (1024, 24, 16, 16)
    assert [i + 1 for i in c.global_layers] == list(range(3, 25, 3))


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_every_preset_validates(name):
    ViTConfig.preset(name).validate()


def test_tiny_preset_builds_and_overrides_apply():
    model = SparseViT(ViTConfig.preset("tiny", depth=2, global_layers=(1,)))
    assert len(model.blocks) == 2
    assert model.spec_fields((128, 352))["grid"] == (8, 22)


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"heads": 5}, "heads: 5 does not divide dim 128; use a divisor of dim"),
        ({"dim": 120, "heads": 20}, "rope: head width 6"),
        ({"global_layers": (6,)}, r"global_layers: \[6\] outside 0..5"),
        ({"mlp": "relu"}, "mlp: 'relu' is unknown"),
        ({"stem": "conv", "patch": 14}, "patch: 14 must be a power of two"),
        ({"drop_path": 1.0}, r"drop_path: 1.0 is outside \[0, 1\)"),
    ],
)
def test_invalid_values_name_the_key(overrides, message):
    with pytest.raises(ValueError, match=message):
        ViTConfig.preset("tiny", **overrides).validate()


def test_unknown_preset_lists_the_known_ones():
    with pytest.raises(ValueError, match=r"preset: 'vit-h' is unknown; use one of \['tiny'"):
        ViTConfig.preset("vit-h")
