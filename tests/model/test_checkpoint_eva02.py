"""Loading timm-layout EVA-02 state dicts (built here, never downloaded) into SparseViT."""

import logging
import os
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from safetensors.torch import save_file

from sparsekit.errors import UserError
from sparsekit.model.checkpoint import load_eva02, resize_patch_kernel
from sparsekit.model.vit import SparseViT, ViTConfig

DIM, HIDDEN = 32, 48
CLASSIFIER = ["cls_token", "fc_norm.bias", "fc_norm.weight", "head.bias", "head.weight"]


def config(**overrides):
    base = dict(dim=DIM, depth=2, heads=2, mlp="swiglu", mlp_ratio=HIDDEN / DIM, mlp_norm=True,
                window=4, global_layers=(1,), pos_grid=(6, 10), stem="patch")  # fmt: skip
    return ViTConfig(**{**base, **overrides})


def timm_eva02(dim=DIM, depth=2, patch=14, grid=16, seed=0):
    """A state dict in timm's eva02 layout: separate q/k/v, SwiGLU with sub-LN, class token."""
    g = torch.Generator().manual_seed(seed)

    def r(*shape):
        return torch.randn(*shape, generator=g)

    sd = {
        "cls_token": r(1, 1, dim),
        "pos_embed": r(1, 1 + grid * grid, dim),
        "patch_embed.proj.weight": r(dim, 3, patch, patch),
        "patch_embed.proj.bias": r(dim),
        "fc_norm.weight": r(dim),
        "fc_norm.bias": r(dim),
        "head.weight": r(10, dim),
        "head.bias": r(10),
    }
    for i in range(depth):
        p = f"blocks.{i}."
        for n in ("norm1", "norm2"):
            sd[p + n + ".weight"], sd[p + n + ".bias"] = r(dim), r(dim)
        for n in "qkv":
            sd[p + f"attn.{n}_proj.weight"] = r(dim, dim)
        sd[p + "attn.q_proj.bias"], sd[p + "attn.v_proj.bias"] = r(dim), r(dim)
        sd[p + "attn.proj.weight"], sd[p + "attn.proj.bias"] = r(dim, dim), r(dim)
        for n in ("fc1_g", "fc1_x"):
            sd[p + f"mlp.{n}.weight"], sd[p + f"mlp.{n}.bias"] = r(HIDDEN, dim), r(HIDDEN)
        sd[p + "mlp.norm.weight"], sd[p + "mlp.norm.bias"] = r(HIDDEN), r(HIDDEN)
        sd[p + "mlp.fc2.weight"], sd[p + "mlp.fc2.bias"] = r(dim, HIDDEN), r(dim)
    return sd


def test_timm_eva02_checkpoint_maps_every_parameter(tmp_path):
    path = tmp_path / "eva02.safetensors"
    sd = timm_eva02()
    save_file(sd, str(path))
    model = SparseViT(config())
    report = load_eva02(model, path)
    assert report.missing == []
    assert report.unexpected == CLASSIFIER
    assert report.resized == ["patch_embed.proj.weight 14 -> 16", "pos_embed 16x16 -> 6x10"]
    ours = model.state_dict()
    qkv = torch.cat([sd[f"blocks.0.attn.{n}_proj.weight"] for n in "qkv"])
    assert torch.equal(ours["blocks.0.attn.qkv.weight"], qkv)
    bias = ours["blocks.0.attn.qkv.bias"]
    assert torch.equal(bias[:DIM], sd["blocks.0.attn.q_proj.bias"])
    assert torch.equal(bias[DIM : 2 * DIM], torch.zeros(DIM))  # EVA-02 has no key bias
    assert torch.equal(bias[2 * DIM :], sd["blocks.0.attn.v_proj.bias"])
    fc1 = torch.cat([sd["blocks.1.mlp.fc1_g.weight"], sd["blocks.1.mlp.fc1_x.weight"]])
    assert torch.equal(ours["blocks.1.mlp.fc1.weight"], fc1)
    assert torch.equal(ours["blocks.1.mlp.norm.weight"], sd["blocks.1.mlp.norm.weight"])


def export_timm(model):
    """Our weights in timm's eva02 layout (the inverse mapping), for a round trip."""
    out = {"cls_token": torch.zeros(1, 1, DIM)}
    for k, v in model.state_dict().items():
        if k == "pos_embed":
            out[k] = torch.cat([torch.zeros(1, 1, DIM), v], 1)
        elif k.endswith("attn.qkv.weight"):
            for n, part in zip("qkv", v.chunk(3), strict=True):
                out[k.replace("qkv.", f"{n}_proj.")] = part
        elif k.endswith("attn.qkv.bias"):
            q, _, value = v.chunk(3)
            out[k.replace("qkv.", "q_proj.")], out[k.replace("qkv.", "v_proj.")] = q, value
        elif ".mlp.fc1." in k:
            gate, value = v.chunk(2)
            out[k.replace("fc1.", "fc1_g.")], out[k.replace("fc1.", "fc1_x.")] = gate, value
        else:
            out[k] = v
    return out


def test_round_trip_through_the_timm_layout_gives_identical_outputs(tmp_path):
    torch.manual_seed(0)
    source = SparseViT(config(rope=True)).eval()
    with torch.no_grad():
        for block in source.blocks:
            block.attn.qkv.bias[DIM : 2 * DIM] = 0  # the timm layout has no key bias
    path = tmp_path / "eva02.pth"
    torch.save({"model": export_timm(source), "epoch": torch.tensor(3)}, path)
    target = SparseViT(config(rope=True)).eval()
    report = load_eva02(target, path)
    assert report.missing == [] and report.unexpected == ["cls_token"] and report.resized == []
    images = torch.randn(2, 3, 96, 160)
    assert torch.equal(target.forward_dense(images), source.forward_dense(images))


def test_wrong_width_is_a_user_error_naming_file_key_and_shapes(tmp_path):
    path = tmp_path / "eva02_large.safetensors"
    save_file(timm_eva02(dim=48), str(path))
    with pytest.raises(UserError) as err:
        load_eva02(SparseViT(config()), path)
    line = err.value.line()
    assert "eva02_large.safetensors" in line and "patch_embed.proj.weight" in line
    assert "[48, 3, 14, 14]" in line and "expects width 32" in line


def test_wrong_mlp_kind_names_the_key_and_both_shapes(tmp_path):
    path = tmp_path / "eva02.safetensors"
    save_file(timm_eva02(), str(path))
    with pytest.raises(UserError, match=r"blocks.0.mlp.fc1.weight.*\[96, 32\].*\[128, 32\]"):
        load_eva02(SparseViT(config(mlp="gelu", mlp_ratio=4.0, mlp_norm=False)), path)


def test_depth_differences_are_reported_as_missing_and_unexpected(tmp_path, caplog):
    path = tmp_path / "eva02.safetensors"
    save_file(timm_eva02(depth=2), str(path))
    with caplog.at_level(logging.WARNING, logger="sparsekit.model.checkpoint"):
        deeper = load_eva02(SparseViT(config(depth=3)), path)
    assert deeper.missing and all(k.startswith("blocks.2.") for k in deeper.missing)
    assert "missing (left as initialised): blocks.2." in caplog.text
    shallower = load_eva02(SparseViT(config(depth=1, global_layers=(0,))), path)
    assert any(k.startswith("blocks.1.") for k in shallower.unexpected)


def test_baai_original_names_load_like_timm_names(tmp_path):
    renames = {"mlp.norm.": "mlp.ffn_ln.", "mlp.fc1_g.": "mlp.w1.", "mlp.fc1_x.": "mlp.w2.",
               "mlp.fc2.": "mlp.w3.", "attn.q_proj.bias": "attn.q_bias",
               "attn.v_proj.bias": "attn.v_bias"}  # fmt: skip
    sd = {}
    for k, v in timm_eva02().items():
        for new, old in renames.items():
            k = k.replace(new, old)
        sd[k] = v
    path = tmp_path / "eva02_B_pt.pt"
    torch.save({"module": sd}, path)
    report = load_eva02(SparseViT(config()), path)
    assert report.missing == [] and report.unexpected == CLASSIFIER


def test_resized_patch_kernel_responds_to_a_resized_patch_as_before():
    torch.manual_seed(0)
    w14 = torch.randn(4, 3, 14, 14, dtype=torch.float64)
    w16 = resize_patch_kernel(w14, 16)
    x = torch.randn(5, 3, 14, 14, dtype=torch.float64)
    x16 = F.interpolate(x, size=(16, 16), mode="bilinear", align_corners=False)
    torch.testing.assert_close(
        torch.einsum("bchw,ochw->bo", x16, w16), torch.einsum("bchw,ochw->bo", x, w14)
    )


def test_missing_and_unreadable_files_are_user_errors(tmp_path):
    with pytest.raises(UserError, match="checkpoint file not found"):
        load_eva02(SparseViT(config()), tmp_path / "none.pth")
    bad = tmp_path / "bad.pth"
    bad.write_text("not a checkpoint")
    with pytest.raises(UserError, match="bad.pth: cannot read checkpoint"):
        load_eva02(SparseViT(config()), bad)


def test_nan_meta_and_pipe_checkpoints_are_named(tmp_path):
    sd = timm_eva02()
    sd["blocks.1.attn.proj.weight"][0, 0] = float("nan")
    nan = tmp_path / "nan.pth"
    torch.save(sd, nan)
    with pytest.raises(UserError, match="NaN or infinite") as err:
        load_eva02(SparseViT(config()), nan)
    assert err.value.key == "blocks.1.attn.proj.weight"
    meta = tmp_path / "meta.pth"
    torch.save({**timm_eva02(), "pos_embed": torch.empty(1, 257, DIM, device="meta")}, meta)
    with pytest.raises(UserError, match="without values") as err:
        load_eva02(SparseViT(config()), meta)
    assert err.value.key == "pos_embed"
    fifo = tmp_path / "pipe.pth"
    os.mkfifo(fifo)
    with pytest.raises(UserError, match="named pipe"):  # reading would wait for a writer
        load_eva02(SparseViT(config()), fifo)


MICRO = Path(__file__).parents[1] / "train" / "micro.toml"
# The micro recipe's ViT in EVA-02's shape (SwiGLU with sub-LN, a patch stem), so that
# `timm_eva02` fits it.
EVA_SHAPED = ["model.vit.mlp='swiglu'", f"model.vit.mlp_ratio={HIDDEN / DIM}",
              "model.vit.mlp_norm=true", "model.vit.stem='patch'"]  # fmt: skip


def trainer_of(recipe, out):
    from sparsekit.train.distributed import World
    from sparsekit.train.loop import Trainer

    return Trainer(recipe, out, lambda: lambda *_: iter(()), World(0, 1))


def test_train_backbone_init_starts_the_vit_from_eva02_at_init_lr_scale(tmp_path):
    from sparsekit.recipe import load_recipe

    sd = timm_eva02()
    save_file(sd, str(tmp_path / "eva02.safetensors"))
    (tmp_path / "r.toml").write_text(
        f'base = "{MICRO}"\n[train]\nbackbone_init = "eva02.safetensors"\ninit_lr_scale = 0.1\n'
    )
    recipe = load_recipe(tmp_path / "r.toml", EVA_SHAPED)
    assert recipe.train.backbone_init == str(tmp_path / "eva02.safetensors")  # made absolute
    trainer = trainer_of(recipe, tmp_path / "run")
    ours = trainer.model.state_dict()
    assert torch.equal(ours["backbone.blocks.1.norm2.weight"], sd["blocks.1.norm2.weight"])
    assert torch.equal(ours["backbone.patch_embed.proj.bias"], sd["patch_embed.proj.bias"])
    lrs = {
        name: group["lr"]
        for group in trainer.optimizer.param_groups
        for p in group["params"]
        for name, q in trainer.model.named_parameters()
        if p is q
    }
    assert lrs["backbone.blocks.0.attn.qkv.weight"] == pytest.approx(recipe.train.lr * 0.1)
    assert lrs["decoder.layers.0.ffn.0.weight"] == pytest.approx(recipe.train.lr)


def test_train_init_wins_over_backbone_init(tmp_path):
    from sparsekit.recipe import load_recipe

    save_file(timm_eva02(), str(tmp_path / "eva02.safetensors"))
    dense = trainer_of(load_recipe(MICRO, EVA_SHAPED), tmp_path / "a").model
    torch.save({"model": dense.state_dict()}, tmp_path / "dense.pt")
    sets = [*EVA_SHAPED, f"train.init={tmp_path / 'dense.pt'}",
            f"train.backbone_init={tmp_path / 'eva02.safetensors'}"]  # fmt: skip
    model = trainer_of(load_recipe(MICRO, sets), tmp_path / "b").model
    for key, value in dense.state_dict().items():
        assert torch.equal(model.state_dict()[key], value), key


def test_a_backbone_init_that_does_not_fit_is_one_line_exit_2(cli, tmp_path):
    save_file(timm_eva02(), str(tmp_path / "eva02.safetensors"))
    cache = tmp_path / "cache"
    args = ["train", str(MICRO), "--out", str(tmp_path / "run"), "--set"]
    code, _, err = cli(
        *args,
        f"data.cache_dir={cache}",
        "--set",
        f"train.backbone_init={tmp_path / 'eva02.safetensors'}",
    )
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert "eva02.safetensors" in err and "another architecture" in err
    # ... before the data: no scene of the fresh cache was generated for a run that cannot start.
    assert not list(cache.rglob("annotations.npz"))
    code, _, err = cli(*args, f"train.backbone_init={tmp_path / 'none.safetensors'}")
    assert code == 2 and "none.safetensors: checkpoint file not found" in err


@pytest.mark.parametrize("prefix", ["backbone.net.", "img_backbone.", "module.backbone."])
def test_a_detectors_backbone_prefix_is_read_through(tmp_path, prefix):
    """detectron2's ViTDet keeps the EVA-02 detection weights under `backbone.net.`, StreamPETR
    (mmdet3d) its backbone under `img_backbone.`; before, those loaded no tensor at all, with
    only warnings to say so."""
    sd = {prefix + k: v for k, v in timm_eva02().items()}
    sd["pts_bbox_head.cls_branches.0.weight"] = torch.zeros(10, DIM)  # the detector's own head
    path = tmp_path / "detector.pth"
    torch.save({"state_dict": sd}, path)
    report = load_eva02(SparseViT(config()), path)
    assert report.missing == []
    assert report.unexpected == sorted([*CLASSIFIER, "pts_bbox_head.cls_branches.0.weight"])


def test_a_checkpoint_of_which_no_tensor_fits_is_a_user_error(tmp_path):
    path = tmp_path / "other.pth"
    torch.save({"encoder.layer.0.weight": torch.zeros(4, 4), "head.bias": torch.zeros(4)}, path)
    with pytest.raises(UserError, match=r"no tensor fits this ViT \(its keys begin encoder"):
        load_eva02(SparseViT(config()), path)
