"""EVA-02 checkpoints in timm's layout, checked against timm's own rules (restated here).

timm's `eva.py` resizes the position table with `resample_abs_pos_embed` (class token kept
aside, the grid resized by `F.interpolate(mode="bicubic", antialias=True)`), resamples a patch
kernel of another size with `resample_patch_embed` (the pseudo-inverse of the bicubic,
antialiased resize of each basis patch), skips the `rope` buffers, renames BAAI's `mlp.w12` to
the packed `mlp.fc1`, and computes a block as
`x + g1 * proj(norm(attn(rope(q), rope(k), v)))`, then `x + g2 * fc2(norm(silu(g) * x))`
with RoPE rotating adjacent channel pairs, rows in the first half of a head and columns in the
second, at positions scaled by `ref_feat_shape / feat_shape`.
"""

import math

import pytest
import torch
import torch.nn.functional as F
from safetensors.torch import save_file

from sparsekit.errors import UserError
from sparsekit.model.checkpoint import load_eva02
from sparsekit.model.vit import SparseViT, ViTConfig

DIM, HEADS, HIDDEN = 32, 2, 48


def config(**overrides):
    base = dict(dim=DIM, depth=1, heads=HEADS, mlp="swiglu", mlp_ratio=HIDDEN / DIM,
                mlp_norm=True, window=4, global_layers=(0,), pos_grid=(5, 5), stem="patch",
                rope=True)  # fmt: skip
    return ViTConfig(**{**base, **overrides})


def eva02(dim=DIM, depth=1, patch=16, grid=(5, 5), cls=True, gamma=False, seed=0):
    """A timm eva02 state dict: separate q/k/v (no key bias), SwiGLU with sub-LN."""
    g = torch.Generator().manual_seed(seed)

    def r(*shape, scale=0.3):
        return torch.randn(*shape, generator=g, dtype=torch.float64) * scale

    sd = {
        "pos_embed": r(1, int(cls) + grid[0] * grid[1], dim),
        "patch_embed.proj.weight": r(dim, 3, patch, patch, scale=0.05),
        "patch_embed.proj.bias": r(dim),
    }
    if cls:
        sd["cls_token"] = r(1, 1, dim)
    for i in range(depth):
        p = f"blocks.{i}."
        for n in ("norm1", "norm2"):
            sd[p + n + ".weight"], sd[p + n + ".bias"] = 1 + r(dim), r(dim)
        for n in "qkv":
            sd[p + f"attn.{n}_proj.weight"] = r(dim, dim)
        sd[p + "attn.q_proj.bias"], sd[p + "attn.v_proj.bias"] = r(dim), r(dim)
        sd[p + "attn.proj.weight"], sd[p + "attn.proj.bias"] = r(dim, dim), r(dim)
        for n in ("fc1_g", "fc1_x"):
            sd[p + f"mlp.{n}.weight"], sd[p + f"mlp.{n}.bias"] = r(HIDDEN, dim), r(HIDDEN)
        sd[p + "mlp.norm.weight"], sd[p + "mlp.norm.bias"] = 1 + r(HIDDEN), r(HIDDEN)
        sd[p + "mlp.fc2.weight"], sd[p + "mlp.fc2.bias"] = r(dim, HIDDEN), r(dim)
        if gamma:
            sd[p + "gamma_1"], sd[p + "gamma_2"] = r(dim), r(dim)
    return sd


def save(sd, path):
    save_file({k: v.contiguous() for k, v in sd.items()}, str(path))
    return path


# --- timm's rules, restated ------------------------------------------------------------------


def timm_pos_resize(table, new, prefix=1):
    """`resample_abs_pos_embed`: the grid part resized bicubically with antialiasing."""
    side = math.isqrt(table.shape[1] - prefix)
    grid = table[:, prefix:].reshape(1, side, side, -1).permute(0, 3, 1, 2).float()
    out = F.interpolate(grid, size=new, mode="bicubic", antialias=True)
    return out.permute(0, 2, 3, 1).reshape(1, new[0] * new[1], -1)


def timm_patch_resample(weight, new):
    """`resample_patch_embed`: pinv of the matrix whose rows are the resized basis patches."""
    old = weight.shape[-1]
    rows = []
    for i in range(old * old):
        basis = torch.zeros(old * old, dtype=torch.float64)
        basis[i] = 1.0
        resized = F.interpolate(
            basis.view(1, 1, old, old), size=(new, new), mode="bicubic", antialias=True
        )
        rows.append(resized.reshape(-1))
    pinv = torch.linalg.pinv(torch.stack(rows))  # [new^2, old^2]
    flat = weight.reshape(-1, old * old).to(torch.float64)
    return (flat @ pinv.T).reshape(*weight.shape[:2], new, new)


def timm_rope(rows, cols, head_dim, ref=16, theta=10000.0):
    """timm's RotaryEmbeddingCat (in_pixels=False): sin, cos `[rows * cols, head_dim]`."""
    bands = head_dim // 4
    freqs = 1.0 / theta ** (torch.arange(bands, dtype=torch.float64) / bands)
    t = [torch.arange(rows, dtype=torch.float64) / rows * ref,
         torch.arange(cols, dtype=torch.float64) / cols * ref]  # fmt: skip
    grid = torch.stack(torch.meshgrid(*t, indexing="ij"), -1)  # [rows, cols, 2]
    angles = (grid.unsqueeze(-1) * freqs).reshape(rows * cols, -1)
    return angles.sin().repeat_interleave(2, -1), angles.cos().repeat_interleave(2, -1)


def timm_rot(x):
    return torch.stack([-x[..., 1::2], x[..., ::2]], -1).reshape(x.shape)


def timm_attention(sd, p, x, sin, cos):
    """EvaAttention with q_proj/k_proj/v_proj (no key bias) on tokens `x` `[B, N, C]`."""
    b, n, c = x.shape

    def heads(t):
        return t.reshape(b, n, HEADS, -1).transpose(1, 2)

    q = heads(F.linear(x, sd[p + "attn.q_proj.weight"], sd[p + "attn.q_proj.bias"]))
    k = heads(F.linear(x, sd[p + "attn.k_proj.weight"]))
    v = heads(F.linear(x, sd[p + "attn.v_proj.weight"], sd[p + "attn.v_proj.bias"]))
    q, k = q * cos + timm_rot(q) * sin, k * cos + timm_rot(k) * sin
    out = torch.softmax(q @ k.transpose(-2, -1) / math.sqrt(c // HEADS), -1) @ v
    return out.transpose(1, 2).reshape(b, n, c)


def timm_block(sd, p, x, attend):
    """EvaBlock (pre-norm, SwiGLU with sub-LN, optional layer scale) on `x` `[B, N, C]`."""
    ones = torch.ones(DIM, dtype=x.dtype)
    g1, g2 = sd.get(p + "gamma_1", ones), sd.get(p + "gamma_2", ones)
    h = F.layer_norm(x, (DIM,), sd[p + "norm1.weight"], sd[p + "norm1.bias"])
    h = F.linear(attend(h), sd[p + "attn.proj.weight"], sd[p + "attn.proj.bias"])
    x = x + g1 * h
    h = F.layer_norm(x, (DIM,), sd[p + "norm2.weight"], sd[p + "norm2.bias"])
    gate = F.linear(h, sd[p + "mlp.fc1_g.weight"], sd[p + "mlp.fc1_g.bias"])
    value = F.linear(h, sd[p + "mlp.fc1_x.weight"], sd[p + "mlp.fc1_x.bias"])
    h = F.layer_norm(F.silu(gate) * value, (HIDDEN,), sd[p + "mlp.norm.weight"],
                     sd[p + "mlp.norm.bias"])  # fmt: skip
    return x + g2 * F.linear(h, sd[p + "mlp.fc2.weight"], sd[p + "mlp.fc2.bias"])


def timm_tokens(sd, images):
    """Patch embedding plus the position table's grid part (a detector has no class token)."""
    x = F.conv2d(images, sd["patch_embed.proj.weight"], sd["patch_embed.proj.bias"], stride=16)
    return x.flatten(2).transpose(1, 2) + sd["pos_embed"][:, 1:]


# --- the tests ------------------------------------------------------------------------------


@pytest.mark.parametrize("grid", [(6, 10), (20, 50)])  # smaller (one axis) and larger
def test_position_table_is_resized_as_timm_resizes_it(tmp_path, grid):
    sd = eva02(grid=(16, 16))
    model = SparseViT(config(pos_grid=grid))
    report = load_eva02(model, save(sd, tmp_path / "eva02.safetensors"))
    assert report.resized == [f"pos_embed 16x16 -> {grid[0]}x{grid[1]}"]
    expected = timm_pos_resize(sd["pos_embed"], grid).float()  # the class token dropped
    torch.testing.assert_close(model.pos_embed.detach(), expected, atol=1e-6, rtol=1e-6)


def test_patch14_kernel_is_resampled_as_timm_resamples_it(tmp_path):
    sd = eva02(patch=14)
    model = SparseViT(config())
    report = load_eva02(model, save(sd, tmp_path / "eva02_base_patch14_224.safetensors"))
    assert report.resized == ["patch_embed.proj.weight 14 -> 16"]
    expected = timm_patch_resample(sd["patch_embed.proj.weight"], 16).float()
    got = model.patch_embed.proj.weight.detach()
    torch.testing.assert_close(got, expected, atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("gamma", [False, True])
def test_a_loaded_global_block_computes_timms_eva_block(tmp_path, gamma):
    sd = eva02(gamma=gamma)
    model = SparseViT(config()).double().eval()
    report = load_eva02(model, save(sd, tmp_path / "eva02.safetensors"))
    assert report.missing == [] and report.unexpected == ["cls_token"]
    images = torch.randn(2, 3, 80, 80, generator=torch.Generator().manual_seed(1)).double()
    sin, cos = timm_rope(5, 5, DIM // HEADS)  # timm: feat_shape 5x5, ref_feat_shape 16x16
    x = timm_tokens(sd, images)
    expected = timm_block(
        sd, "blocks.0.", x, lambda h: timm_attention(sd, "blocks.0.", h, sin, cos)
    )
    with torch.no_grad():
        got = model.forward_dense(images).flatten(2).transpose(1, 2)
    torch.testing.assert_close(got, expected, atol=1e-10, rtol=1e-10)


def test_a_loaded_windowed_block_computes_eva02_det_window_attention(tmp_path):
    """EVA-02's ViTDet backbone: each 4x4 window attends within itself, RoPE at the window's own
    positions 0..3 scaled to the pretraining grid (16 / 4)."""
    sd = eva02(grid=(8, 8))
    model = SparseViT(config(pos_grid=(8, 8), global_layers=())).double().eval()
    load_eva02(model, save(sd, tmp_path / "eva02.safetensors"))
    images = torch.randn(1, 3, 128, 128, generator=torch.Generator().manual_seed(2)).double()
    sin, cos = timm_rope(4, 4, DIM // HEADS)

    def attend(h):  # [1, 64, C] -> windows [4, 16, C] and back
        w = h.view(1, 2, 4, 2, 4, DIM).permute(0, 1, 3, 2, 4, 5).reshape(4, 16, DIM)
        out = timm_attention(sd, "blocks.0.", w, sin, cos)
        return out.view(1, 2, 2, 4, 4, DIM).permute(0, 1, 3, 2, 4, 5).reshape(1, 64, DIM)

    expected = timm_block(sd, "blocks.0.", timm_tokens(sd, images), attend)
    with torch.no_grad():
        got = model.forward_dense(images).flatten(2).transpose(1, 2)
    torch.testing.assert_close(got, expected, atol=1e-10, rtol=1e-10)


def test_rope_buffers_are_skipped_as_timm_skips_them(tmp_path):
    sd = eva02()
    sd["rope.freqs_cos"], sd["rope.freqs_sin"] = torch.ones(25, 16), torch.zeros(25, 16)
    sd["blocks.0.attn.rope.freqs_cos"] = torch.zeros(16, DIM // HEADS)  # EVA-02 det's per block
    report = load_eva02(SparseViT(config()), save(sd, tmp_path / "eva02.safetensors"))
    assert report.unexpected == ["cls_token"]


def test_baai_packed_swiglu_w12_loads_as_fc1(tmp_path):
    """BAAI's SwiGLU without sub-LN packs gate and value as `mlp.w12` (timm: `mlp.fc1`)."""
    sd = eva02()
    for suffix in ("weight", "bias"):
        gate, value = sd.pop(f"blocks.0.mlp.fc1_g.{suffix}"), sd.pop(f"blocks.0.mlp.fc1_x.{suffix}")
        sd[f"blocks.0.mlp.w12.{suffix}"] = torch.cat([gate, value])
        del sd[f"blocks.0.mlp.norm.{suffix}"]
    model = SparseViT(config(mlp_norm=False))
    report = load_eva02(model, save(sd, tmp_path / "eva02_S.safetensors"))
    assert report.missing == [] and report.unexpected == ["cls_token"]
    expected = sd["blocks.0.mlp.w12.weight"].float()
    assert torch.equal(model.state_dict()["blocks.0.mlp.fc1.weight"], expected)


class NotWeights:
    """A pickled object that needs this module's code to load."""

    def __init__(self) -> None:
        self.payload = torch.zeros(2)


def test_a_pickle_that_needs_code_is_refused_in_one_line(tmp_path):
    path = tmp_path / "eva02.pth"
    torch.save({"model": NotWeights()}, path)
    with pytest.raises(UserError) as err:
        load_eva02(SparseViT(config()), path)
    line = err.value.line()
    assert "\n" not in line and "eva02.pth" in line and "cannot read checkpoint" in line
    assert "UnpicklingError" in line


def test_a_class_token_free_table_of_another_width_is_refused(tmp_path):
    """timm's `class_token=False` tables have no prefix; a 48-wide one does not fit width 32."""
    sd = eva02(cls=False)
    model = SparseViT(config())
    report = load_eva02(model, save(sd, tmp_path / "eva02.safetensors"))
    assert report.unexpected == [] and report.resized == []
    assert torch.equal(model.pos_embed.detach(), sd["pos_embed"].float())
    wide = eva02(dim=48, cls=False)
    with pytest.raises(UserError, match=r"eva02_wide.safetensors: patch_embed.proj.weight"):
        load_eva02(model, save(wide, tmp_path / "eva02_wide.safetensors"))


@pytest.mark.parametrize("preset", ["vit-b", "vit-l"])
def test_the_paper_presets_have_the_sub_ln_of_timms_eva02_and_none_on_attention(preset):
    """timm's `eva02_base_patch14_224` and `eva02_large_patch14_224` set `swiglu_mlp=True,
    scale_mlp=True` and no `scale_attn_inner` (that one is EVA-CLIP's), as EVA-02's detection
    blocks put their sub-LN in the MLP only. vit-l had an attention sub-LN: the checkpoint then
    left 48 LayerNorms missing, and they are no identity."""
    from sparsekit.model.vit import ViTConfig

    config = ViTConfig.preset(preset)
    assert (config.mlp, config.mlp_norm, config.attn_norm) == ("swiglu", True, False)
