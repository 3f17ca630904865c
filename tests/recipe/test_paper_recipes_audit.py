"""The paper recipes (`recipes/paper/`) reproduce the SToRe3D paper's setup where it states one.

Every expected value below is restated from the paper (main text, "Implementation Details";
supplement, Section "Implementation Details", its Tables of model configuration and training
hyperparameters and of token pruning schedules) or from the reference systems it follows
(StreamPETR's EVA-02 config, ToC3D, DynamicViT, nuScenes), never read from sparsekit.
"""

from __future__ import annotations

import re
import shutil
import tomllib
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
import torch

from sparsekit import registry
from sparsekit.cli import main
from sparsekit.data.cameras import CAMERA_NAMES
from sparsekit.data.nuscenes_splits import split_scene_names
from sparsekit.recipe import load_recipe
from sparsekit.recipe.schema import Recipe
from sparsekit.train.build import build_detector

PAPER = Path(__file__).resolve().parents[2] / "recipes" / "paper"
RECIPES = sorted(PAPER.glob("vit-*.toml"))
STRATEGIES = ("dense", "random", "dynamicvit", "toc3d", "store3d")
FRACTIONS = {"1_2": 0.5, "1_3": 0.3, "1_10": 0.1}

# Supplement, "Model configuration and training hyperparameters" and the text beside it.
# Global layers are the supplement's 1-based ones ([3, 6, .., 24] and [2, 4, .., 12]).
BACKBONES = {
    "l": dict(dim=1024, depth=24, heads=16, window=16, drop_path=0.3, windowed=16, glob=8,
              global_1based=[3, 6, 9, 12, 15, 18, 21, 24]),
    "b": dict(dim=768, depth=12, heads=12, window=14, drop_path=0.1, windowed=6, glob=6,
              global_1based=[2, 4, 6, 8, 10, 12]),
}  # fmt: skip
# EVA-02's model card: ViT-L 304M parameters, ViT-B 86M (the backbone alone).
EVA02_PARAMS = {"l": 304e6, "b": 86e6}
# nuScenes train: 28,130 samples; 24 epochs at batch 16 on 8 GPUs, StreamPETR's iteration count
# `num_epochs * (28130 // (num_gpus * batch_size))`.
TRAIN_SAMPLES, EPOCHS, GPUS, TOTAL_BATCH = 28_130, 24, 8, 16

# The supplement's Table "Token pruning schedules", as printed: per half, its label, its LKR
# columns, and per TKR (ratios at those columns, MKR). The halves' labels are swapped: a column
# LKR_l names a layer l of the model, and LKR_6 .. LKR_12 (ending at 1.00, the reactivation at
# the last layer) fit only the 12-layer ViT-B, LKR_9 .. LKR_24 only the 24-layer ViT-L; both
# sets of columns are global-attention layers of that model, and each half's MKR is met (below)
# only under its own columns' depth.
PRINTED = {
    "ViT-L": ([6, 8, 10, 12], {0.5: ([0.63, 0.53, 0.50, 1.00], 0.76),
                               0.3: ([0.48, 0.32, 0.30, 1.00], 0.67),
                               0.1: ([0.33, 0.16, 0.10, 1.00], 0.58)}),
    "ViT-B": ([9, 15, 21, 24], {0.5: ([0.63, 0.53, 0.50, 1.00], 0.74),
                                0.3: ([0.48, 0.34, 0.30, 1.00], 0.64),
                                0.1: ([0.33, 0.16, 0.10, 1.00], 0.53)}),
}  # fmt: skip
TABLE = {"b": PRINTED["ViT-L"], "l": PRINTED["ViT-B"]}
DEPTH = {"b": 12, "l": 24}
# ToC3D: fast [0.7, 0.5, 0.5] and faster [0.5, 0.4, 0.3] (the supplement's rows), stages from
# ViT-L's layers 6, 12, 18 (0-based blocks, ToC3D's `toc3d_eva_vit.py`).
TOC3D = {0.5: [0.7, 0.5, 0.5], 0.3: [0.5, 0.4, 0.3]}
TOC3D_VIT_L_STAGES = [6, 12, 18]
# nuScenes' val split (nuscenes-devkit `utils/splits.py`): 150 scenes; a few of each split.
VAL_SCENES, SOME_VAL = 150, ["scene-0003", "scene-0012", "scene-0553", "scene-0916", "scene-1073"]
SOME_TRAIN_OR_TEST = ["scene-0001", "scene-0061", "scene-0077", "scene-1110"]
NUSCENES_CAMERAS = {
    "CAM_FRONT", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT"
}  # fmt: skip


def parts(path: Path) -> tuple[str, str, str]:
    """`vit-l-store3d-1_3.toml` -> ("l", "store3d", "1_3"); dense has no fraction ("")."""
    _, backbone, strategy, *rest = path.stem.split("-")
    return backbone, strategy, rest[0] if rest else ""


@contextmanager
def _quiet() -> Iterator[None]:
    """Without the warnings of a recipe checked where its data and weights are not."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        yield


def _load_quiet(path: Path, overrides: list[str] | None = None) -> Recipe:
    with _quiet():
        return load_recipe(path, overrides or [])


def recipe_of(name: str) -> Recipe:
    return _load_quiet(PAPER / f"{name}.toml")


def built(recipe: Recipe) -> torch.nn.Module:
    with torch.device("meta"):
        return build_detector(recipe)


def test_every_backbone_strategy_and_fraction_has_a_recipe():
    expected = {f"vit-{b}-dense" for b in "bl"} | {
        f"vit-{b}-{s}-{f}" for b in "bl" for s in STRATEGIES[1:] for f in FRACTIONS
    }
    assert {p.stem for p in RECIPES} == expected


@pytest.mark.parametrize("path", RECIPES, ids=lambda p: p.stem)
def test_sparsekit_check_passes(path: Path, capsys: pytest.CaptureFixture[str]):
    # Warnings only (no dataset, no EVA-02 file, no dense run here): the recipe is valid.
    with _quiet():
        assert main(["check", str(path)]) == 0
    out = capsys.readouterr().out
    assert tomllib.loads(out)["name"] == path.stem


@pytest.mark.parametrize("backbone", "bl")
def test_backbone_is_the_supplements(backbone: str):
    want = BACKBONES[backbone]
    recipe = recipe_of(f"vit-{backbone}-dense")
    vit = recipe.model.vit
    assert (vit.patch, vit.dim, vit.depth, vit.heads, vit.window) == (
        16, want["dim"], want["depth"], want["heads"], want["window"]
    )  # fmt: skip
    assert vit.drop_path == want["drop_path"]
    assert sorted(vit.global_layers) == [g - 1 for g in want["global_1based"]]
    assert (len(vit.global_layers), vit.depth - len(vit.global_layers)) == (
        want["glob"],
        want["windowed"],
    )
    model = built(recipe)
    params = sum(p.numel() for n, p in model.named_parameters() if n.startswith("backbone."))
    assert abs(params / EVA02_PARAMS[backbone] - 1) < 0.01


@pytest.mark.parametrize("path", RECIPES, ids=lambda p: p.stem)
def test_detector_and_training_are_the_papers(path: Path):
    recipe = recipe_of(path.stem)
    m, d, t = recipe.model, recipe.model.decoder, recipe.train
    assert (tuple(m.image_size), m.views, m.max_boxes) == ((320, 800), 6, 300)
    assert (d.dim, d.layers, d.num_init_queries, d.num_propagated) == (256, 6, 644, 256)
    assert d.memory_frames == 4 and d.denoise
    assert (t.lr, t.weight_decay, t.bf16) == (4e-4, 0.01, True)
    assert t.batch_size * GPUS == TOTAL_BATCH
    assert t.steps == EPOCHS * (TRAIN_SAMPLES // TOTAL_BATCH) == 42_192
    # Where the paper is silent, StreamPETR's: 500 warm-up iterations, cosine to 1e-3 of lr.
    assert (t.lr_warmup_steps, t.min_lr_ratio, t.grad_clip) == (500, 1e-3, 35.0)


@pytest.mark.parametrize("backbone", "bl")
def test_training_from_scratch_starts_the_vit_from_eva02(backbone: str):
    size = {"l": "large", "b": "base"}[backbone]
    for strategy in ("dense-", "store3d-1_2", "random-1_2"):
        t = recipe_of(f"vit-{backbone}-{strategy}".rstrip("-")).train
        assert t.init == ""
        name = Path(t.backbone_init).name
        assert name.startswith(f"eva02_{size}_patch14") and name.endswith(".safetensors")
        assert Path(t.backbone_init).parent == PAPER / "weights"
        assert t.init_lr_scale == 0.1  # StreamPETR's img_backbone lr_mult


def test_data_is_nuscenes_trainval_with_its_official_val_split():
    recipe = recipe_of("vit-l-store3d-1_2")
    data = recipe.data
    assert (data.source, data.nuscenes_version) == ("nuscenes", "v1.0-trainval")
    assert data.val_split == ""  # the reader's official split (the devkit's `val`)
    everything = [f"scene-{n:04d}" for n in range(1, 1111)]
    val = split_scene_names(everything, data, "val")
    assert len(val) == len(set(val)) == VAL_SCENES
    assert set(SOME_VAL) <= set(val) and not set(SOME_TRAIN_OR_TEST) & set(val)
    assert data.train_split == ""  # the other 700 scenes of v1.0-trainval
    assert len(CAMERA_NAMES) == 6 and set(CAMERA_NAMES) == NUSCENES_CAMERAS


def test_nuscenes_root_is_set_from_the_command_line(tmp_path: Path):
    recipe = _load_quiet(PAPER / "vit-b-dense.toml", [f"data.nuscenes_root={tmp_path}/nusc"])
    assert recipe.data.nuscenes_root == f"{tmp_path}/nusc"


def lkr_mean(columns: list[int], ratios: list[float], depth: int) -> float:
    """The fraction of tokens each of `depth` layers processes, averaged: dense up to the first
    column, then each column's ratio until the next (the last column is the last layer)."""
    per_layer = []
    for layer in range(1, depth + 1):
        started = [r for c, r in zip(columns, ratios, strict=True) if c <= layer]
        per_layer.append(started[-1] if started else 1.0)
    return sum(per_layer) / depth


@pytest.mark.parametrize("backbone", "bl")
def test_each_half_of_the_pruning_table_meets_its_mkr_only_at_its_columns_depth(backbone: str):
    columns, rows = TABLE[backbone]
    other = "l" if backbone == "b" else "b"
    for ratios, mkr in rows.values():
        assert abs(lkr_mean(columns, ratios, DEPTH[backbone]) - mkr) < 0.025
    # The other reading (labels as printed, so these ratios at the other model's columns)
    # misses the MKR at TKR 0.3 and 0.1.
    for tkr in (0.3, 0.1):
        ratios, mkr = rows[tkr]
        assert abs(lkr_mean(TABLE[other][0], ratios, DEPTH[other]) - mkr) > 0.025


@pytest.mark.parametrize("strategy", ["store3d", "random"])
@pytest.mark.parametrize("fraction", FRACTIONS)
@pytest.mark.parametrize("backbone", "bl")
def test_token_schedule_is_the_supplements_table(backbone: str, fraction: str, strategy: str):
    tkr = FRACTIONS[fraction]
    columns, rows = TABLE[backbone]
    ratios = rows[tkr][0]
    recipe = recipe_of(f"vit-{backbone}-{strategy}-{fraction}")
    assert recipe.strategy.tkr == tkr
    schedule = built(recipe).strategy.policies["backbone"].schedule
    depth = DEPTH[backbone]
    # A column LKR_l is the fraction layer l processes: the site before 0-based block l - 1.
    sites = {c - 1: r for c, r in zip(columns[:-1], ratios[:-1], strict=True)}
    assert {i: schedule.keep_ratio_at(i) for i in sites} == pytest.approx(sites)
    assert [i for i in range(depth) if schedule.keep_ratio_at(i) is not None] == sorted(sites)
    # Linear warm-up from dense over the first half of training.
    steps = recipe.train.steps
    first = min(sites)
    assert schedule.keep_ratio_at(first, 0) == 1.0
    assert schedule.keep_ratio_at(first, steps // 2) == pytest.approx(sites[first])
    assert schedule.keep_ratio_at(first, steps // 4) == pytest.approx((1 + sites[first]) / 2, 1e-3)
    if strategy == "store3d":
        assert schedule.reactivate_at == depth - 1  # LKR_L = 1.00


@pytest.mark.parametrize("fraction", FRACTIONS)
def test_store3d_prunes_queries_too(fraction: str):
    recipe = recipe_of(f"vit-l-store3d-{fraction}")
    policies = built(recipe).strategy.policies
    assert set(policies) == {"backbone", "decoder"}
    assert policies["decoder"].schedule.reactivate_at == 5  # before the last of 6 layers
    assert recipe.strategy.buffer == "store" and recipe.strategy.prune == "both"


@pytest.mark.parametrize("tkr", [0.5, 0.3])
def test_toc3d_on_vit_l_is_fast_and_faster(tkr: float):
    fraction = {0.5: "1_2", 0.3: "1_3"}[tkr]
    schedule = built(recipe_of(f"vit-l-toc3d-{fraction}")).strategy.policies["backbone"].schedule
    stages = [*TOC3D_VIT_L_STAGES, 24]
    want = {
        block: ratio
        for start, end, ratio in zip(stages, stages[1:], TOC3D[tkr], strict=False)
        for block in range(start, end)
    }
    assert {
        i: schedule.keep_ratio_at(i) for i in range(24) if schedule.keep_ratio_at(i)
    } == pytest.approx(want)


@pytest.mark.parametrize("fraction", FRACTIONS)
@pytest.mark.parametrize("backbone", "bl")
def test_dynamicvit_keeps_rho_powers_at_quarters_of_the_depth(backbone: str, fraction: str):
    tkr, depth = FRACTIONS[fraction], DEPTH[backbone]
    recipe = recipe_of(f"vit-{backbone}-dynamicvit-{fraction}")
    schedule = built(recipe).strategy.policies["backbone"].schedule
    rho = tkr ** (1 / 3)
    want = {depth // 4: rho, depth // 2: rho**2, 3 * depth // 4: rho**3}
    got = {i: schedule.keep_ratio_at(i) for i in range(depth) if schedule.keep_ratio_at(i)}
    assert got == pytest.approx(want)
    assert recipe.strategy.ratio_weight == 2.0 and recipe.train.init_lr_scale == 0.01


@pytest.mark.parametrize(
    "path", [p for p in RECIPES if parts(p)[1] in ("toc3d", "dynamicvit")], ids=lambda p: p.stem
)
def test_fine_tunes_start_from_the_dense_run_of_their_backbone(path: Path):
    backbone = parts(path)[0]
    init = Path(recipe_of(path.stem).train.init)
    assert init == PAPER.parents[1] / "runs" / f"vit-{backbone}-dense" / "final.pt"


STRATEGY_NAME = re.compile(r'(\[strategy\]\s*\nname = ")([a-z0-9_]+)(")')


@pytest.mark.parametrize("target", STRATEGIES)
def test_swapping_the_name_line_alone_builds_every_strategy(tmp_path: Path, target: str):
    folder = tmp_path / "paper"
    shutil.copytree(PAPER, folder)
    for source in ("vit-b-dense", "vit-b-store3d-1_3", "vit-l-random-1_3", "vit-l-toc3d-1_10",
                   "vit-b-dynamicvit-1_2"):  # fmt: skip
        path = folder / f"{source}.toml"
        path.write_text(STRATEGY_NAME.sub(rf"\g<1>{target}\g<3>", path.read_text()))
        recipe = _load_quiet(path)
        assert type(built(recipe).strategy) is registry.get(target)


COMMENTED_KEY = re.compile(r"^# ([a-z_]+) = (\S+)\s+#", re.M)


@pytest.mark.parametrize(
    "path", [p for p in RECIPES if parts(p)[1] == "store3d"], ids=lambda p: p.stem
)
def test_commented_strategy_keys_exist_with_the_defaults_stated(path: Path):
    config = registry.get("store3d").config_class()
    found = COMMENTED_KEY.findall(path.read_text())
    assert {key for key, _ in found} >= {"variant", "lambda_rel", "tau", "top_queries"}
    for key, value in found:
        assert getattr(config, key) == tomllib.loads(f"v = {value}")["v"], key
