"""Builders of the viz tests: a spec and a scorer small enough to follow every item, and run
folders of a store3d detector small enough that a validation frame takes well under a second,
its weights fresh (seeded), as `sparsekit train` would leave them."""

from __future__ import annotations

from pathlib import Path

import torch

from sparsekit.recipe import load_recipe
from sparsekit.sparsity import DetectorSpec, Scores, SiteContext, SparsityState, Stream
from sparsekit.train.build import build_detector

# A detector spec small enough to follow every item: 2 blocks, 2 x 2 tokens, 4 queries.
SPEC = DetectorSpec(
    backbone_layers=2, backbone_dim=1, global_layers=(1,), window=2, grid=(2, 2), views=1,
    decoder_layers=3, decoder_dim=1, num_queries=4,
)  # fmt: skip


class FirstFeature:
    """Scores each item by its first feature, so the test knows which ones are kept."""

    def __call__(self, stream: Stream, ctx: SiteContext, state: SparsityState) -> Scores:
        return Scores(score=stream.x[..., 0])


BASE = Path(__file__).resolve().parents[2] / "recipes" / "base" / "tiny.toml"

# Tokens thinned before block 1 and reactivated before block 3, queries thinned before decoder
# layer 1 and reactivated before layer 2.
RECIPE = """
base = "{base}"
name = "{name}"

[strategy]
name = "store3d"
tkr = 0.5

[model]
image_size = [64, 192]
fpn_dim = 32

[model.vit]
dim = 32
depth = 4
heads = 2
window = 4
global_layers = [1, 3]
pos_grid = [4, 12]

[model.decoder]
dim = 32
layers = 3
heads = 2
ffn_dim = 64
num_init_queries = 20
image_queries = 10
num_propagated = 10

[data]
train_scenes = 1
val_scenes = 1
frames_per_scene = {frames}
cache_dir = "{cache}"
"""


def micro_run(
    root: Path, name: str = "viz-micro", frames: int = 2, strategy: str = "store3d"
) -> Path:
    """`root/run`: the resolved recipe (under `strategy`) and a `final.pt` of fresh weights
    (seed 0)."""
    source = root / "source.toml"
    text = RECIPE.format(base=BASE, cache=root / "cache", name=name, frames=frames)
    text = text.replace('name = "store3d"', f'name = "{strategy}"')
    source.write_text(text, encoding="utf-8")
    recipe = load_recipe(source)
    run = root / "run"
    run.mkdir()
    recipe.write(run / "recipe.toml")
    torch.manual_seed(0)
    torch.save(build_detector(recipe).state_dict(), run / "final.pt")
    return run
