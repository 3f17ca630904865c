"""Loading EVA-02 weights in the timm layout into a `SparseViT`.

Reads a local `.safetensors` file (via `safetensors`) or a `.pth`/`.pt` file (with
`torch.load(weights_only=True)`), in timm's `eva.py` layout — `patch_embed.proj`, `pos_embed`
with a class token, `blocks.<i>.attn.{q,k,v}_proj` or `attn.qkv` with `q_bias`/`v_bias`,
`mlp.fc1_g`/`mlp.fc1_x` (SwiGLU), `mlp.norm`, ... — or in BAAI's original EVA-02 names, which
are renamed to timm's first (as timm's own `checkpoint_filter_fn` does).

What changes on the way: separate q/k/v projections are packed into `qkv` (EVA-02 has no key
bias; it loads as zero), SwiGLU's gate and value layers into `fc1`, layer-scale vectors are
folded into the layers they scale, the absolute position table loses its class token and is
resized to the model's `pos_grid` as timm resizes it (bicubic, antialiased), and a patch kernel of
another size is resampled so that it responds to a resized patch as the original did to the
original (FlexiViT's pseudo-inverse resize, with timm's bicubic antialiased resize). RoPE's
frequency tables (`rope.*`) are computed, not loaded: they are skipped, as timm skips them.
Classification parts (`cls_token`, `norm`, `fc_norm`, `head`) have no place in a backbone and are
reported as unexpected.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from sparsekit.errors import UserError
from sparsekit.model.vit import SparseViT

log = logging.getLogger(__name__)

# BAAI's EVA-02 names -> timm's (the renames of timm's eva.py checkpoint filter).
_EVA_RENAMES = (
    ("mlp.ffn_ln.", "mlp.norm."),
    ("mlp.w12.", "mlp.fc1."),  # SwiGLU packed (no sub-LN), as timm's GluMlp
    ("mlp.w1.", "mlp.fc1_g."),
    ("mlp.w2.", "mlp.fc1_x."),
    ("mlp.w3.", "mlp.fc2."),
    ("attn.inner_attn_ln.", "attn.norm."),
)
_WRAPPERS = ("model", "module", "state_dict", "model_ema")


@dataclass
class LoadReport:
    """What a checkpoint load did.

    Attributes:
        missing: model parameters the checkpoint had nothing for (left as initialised).
        unexpected: checkpoint entries that were not used.
        resized: human-readable notes on tables and kernels resized on the way.
    """

    missing: list[str] = field(default_factory=list)
    unexpected: list[str] = field(default_factory=list)
    resized: list[str] = field(default_factory=list)


def read_state_dict(path: str | Path) -> dict[str, Tensor]:
    """The tensors of a `.safetensors` or `.pth` checkpoint, unwrapped from `{"model": ...}`."""
    from sparsekit.recipe.load import file_state  # sparsekit.recipe imports the model configs

    path = Path(path)
    if not path.is_file():
        raise UserError(
            f"checkpoint file {file_state(path)}; give the path of a .safetensors or .pth file",
            file=str(path),
        )
    state: Any
    try:
        if path.suffix == ".safetensors":
            from safetensors.torch import load_file

            state = load_file(str(path))
        else:
            state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # any reader failure is a bad file, reported as such
        detail = str(err).splitlines()[0][:200] if str(err).strip() else "no detail"
        raise UserError(
            f"cannot read checkpoint ({type(err).__name__}: {detail}); give a .safetensors or "
            ".pth file of EVA-02 weights in timm's layout",
            file=str(path),
        ) from err
    # Training checkpoints nest the weights: {"model": {...}, "optimizer": {...}, ...}.
    while isinstance(state, dict):
        inner = next((state[k] for k in _WRAPPERS if isinstance(state.get(k), dict)), None)
        if inner is None:
            break
        state = inner
    if not isinstance(state, dict) or not all(isinstance(v, Tensor) for v in state.values()):
        raise UserError("checkpoint holds no state dict of tensors", file=str(path))
    for key, value in state.items():
        if value.is_meta:
            raise UserError(
                "holds a tensor without values (on the meta device); give a checkpoint saved "
                "from trained weights",
                file=str(path),
                key=key,
            )
        if not all_finite(value):
            raise UserError(
                "holds NaN or infinite values; give a checkpoint of finite weights",
                file=str(path),
                key=key,
            )
    return {_timm_name(k): v for k, v in state.items()}


def all_finite(tensor: Tensor) -> bool:
    """Whether every value is finite; torch has no `isfinite` for some 8-bit floats."""
    try:
        return bool(torch.isfinite(tensor).all())
    except (NotImplementedError, RuntimeError):
        return bool(torch.isfinite(tensor.float()).all())


# Prefixes a backbone's keys carry in the detectors' checkpoints: DDP's, mmdet3d's (StreamPETR:
# `img_backbone.`), detectron2's ViTDet (`backbone.net.`, the EVA-02 detection weights) and
# timm-style detectors' (`backbone.`).
_PREFIXES = ("module.", "img_backbone.", "backbone.net.", "backbone.")


def _timm_name(key: str) -> str:
    for prefix in _PREFIXES:
        key = key.removeprefix(prefix)
    for old, new in _EVA_RENAMES:
        key = key.replace(old, new)
    return key


def resize_patch_kernel(
    weight: Tensor, size: int, mode: str = "bilinear", antialias: bool = False
) -> Tensor:
    """Kernel `[C, c, p, p]` -> `[C, c, size, size]` whose response to a patch resized by `mode`
    (`F.interpolate`'s; timm's checkpoint filter: bicubic, antialiased) equals the original's to
    the original patch (FlexiViT, Beyer et al. 2023)."""
    old = weight.shape[-1]
    basis = torch.eye(old * old, dtype=torch.float64).view(-1, 1, old, old)
    # resize(x) = A x for flattened patches: A is [size^2, old^2].
    a = F.interpolate(basis, size=(size, size), mode=mode, antialias=antialias)
    a = a.view(old * old, size * size).T
    flat = weight.to(torch.float64).reshape(-1, old * old).T  # [old^2, C * c]
    new = torch.linalg.pinv(a.T) @ flat  # solves A^T w_new = w_old
    return new.T.reshape(*weight.shape[:2], size, size).to(weight.dtype)


def resize_position_table(
    table: Tensor, grid: tuple[int, int], from_grid: tuple[int, int] | None = None
) -> tuple[Tensor, tuple[int, int]]:
    """timm's `pos_embed` `[1, prefix + n, C]` -> `[1, rows * cols, C]` for `grid`, and the
    checkpoint's grid: `from_grid` if given, else `grid` when the count fits it, else square.
    A class token (prefix 1) is dropped; the grid is resized as timm's `resample_abs_pos_embed`
    resizes it (bicubic, antialiased; torch's antialiased bicubic differs from the
    plain one even when enlarging)."""
    n = table.shape[1]
    if from_grid is None and n - grid[0] * grid[1] in (0, 1):
        from_grid = grid
    if from_grid is None:
        side = math.isqrt(n)
        if side * side != n:
            side = math.isqrt(n - 1)
        from_grid = (side, side)
    prefix = n - from_grid[0] * from_grid[1]
    if prefix not in (0, 1):
        raise ValueError(f"pos_embed of {n} entries is not a {from_grid} grid plus a class token")
    patches = table[:, prefix:].reshape(1, *from_grid, -1).permute(0, 3, 1, 2)
    if tuple(from_grid) != tuple(grid):
        patches = F.interpolate(patches.float(), size=grid, mode="bicubic", antialias=True)
    return patches.flatten(2).transpose(1, 2).to(table.dtype), (from_grid[0], from_grid[1])


def load_eva02(
    model: SparseViT, path: str | Path, checkpoint_grid: tuple[int, int] | None = None
) -> LoadReport:
    """Load a timm-layout EVA-02 checkpoint into `model`; returns (and logs) what was missing.

    Args:
        model: the backbone to fill.
        path: the `.safetensors` or `.pth` file.
        checkpoint_grid: the checkpoint's position-table grid, when it is not square.

    Raises:
        UserError: the file cannot be read, or a tensor's shape belongs to another architecture.
    """
    source = read_state_dict(path)
    target = model.state_dict()
    used: set[str] = set()
    report = LoadReport()
    loaded: dict[str, Tensor] = {}

    def take(key: str) -> Tensor | None:
        if key not in source:
            return None
        used.add(key)
        if not source[key].is_floating_point():  # cast to float, its values would be nonsense
            raise UserError(
                f"dtype {source[key].dtype} holds no weights; give a checkpoint of floating-point "
                "weights (float32, float16 or bfloat16)",
                file=str(path),
                key=key,
            )
        return source[key]

    def cat(keys: list[str]) -> Tensor | None:
        """The tensors of `keys` packed into one (q, k, v; SwiGLU's gate and value), or None
        where one is missing; their shapes must agree but in the first dimension."""
        found = [take(k) for k in keys]
        parts = [t for t in found if t is not None]
        if len(parts) < len(found):
            return None
        first = parts[0]
        for key, t in zip(keys, parts, strict=True):
            if t.ndim == 0 or t.ndim != first.ndim or t.shape[1:] != first.shape[1:]:
                raise UserError(
                    f"shape {list(t.shape)} does not pack with {keys[0]} {list(first.shape)} "
                    "into one tensor: the checkpoint was made for another architecture",
                    file=str(path),
                    key=key,
                )
        return torch.cat(parts)

    def put(name: str, value: Tensor | None, key: str) -> None:
        if value is None:
            return
        if value.shape != target[name].shape:
            raise UserError(
                f"shape {list(value.shape)} does not fit this model's {name} "
                f"{list(target[name].shape)}: the checkpoint was made for another architecture "
                f"(this model: dim {model.config.dim}, mlp {model.config.mlp!r})",
                file=str(path),
                key=key,
            )
        loaded[name] = value.to(target[name].dtype)

    dim = model.config.dim
    if "patch_embed.proj.weight" in target and (w := take("patch_embed.proj.weight")) is not None:
        _check_width(w, 0, dim, path, "patch_embed.proj.weight", ndim=4)
        if w.shape[-1] != w.shape[-2]:
            raise UserError(
                f"found shape {list(w.shape)}, a kernel of {w.shape[-2]}x{w.shape[-1]}; give a "
                "checkpoint with square patches [C, 3, p, p]",
                file=str(path),
                key="patch_embed.proj.weight",
            )
        if w.shape[-1] != model.config.patch:
            report.resized.append(f"patch_embed.proj.weight {w.shape[-1]} -> {model.config.patch}")
            w = resize_patch_kernel(w, model.config.patch, mode="bicubic", antialias=True)
        put("patch_embed.proj.weight", w, "patch_embed.proj.weight")
        put("patch_embed.proj.bias", take("patch_embed.proj.bias"), "patch_embed.proj.bias")
    if (table := take("pos_embed")) is not None:
        _check_width(table, -1, dim, path, "pos_embed", ndim=3)
        grid = (model.config.pos_grid[0], model.config.pos_grid[1])
        try:
            table, from_grid = resize_position_table(table, grid, checkpoint_grid)
        except ValueError as err:
            raise UserError(str(err), file=str(path), key="pos_embed") from err
        if from_grid != grid:
            report.resized.append(f"pos_embed {from_grid[0]}x{from_grid[1]} -> {grid[0]}x{grid[1]}")
        put("pos_embed", table, "pos_embed")
    for i in range(len(model.blocks)):
        _load_block(f"blocks.{i}.", take, cat, put, target, path)
    if not loaded:  # every tensor left as initialised, with nothing but a warning to say so
        first = ", ".join(sorted(source)[:3]) or "none"
        raise UserError(
            f"no tensor fits this ViT (its keys begin {first}); give an EVA-02 checkpoint in "
            "timm's layout (patch_embed.proj.weight, pos_embed, blocks.N.attn.qkv.weight, ...), "
            f"bare or under one of the prefixes {', '.join(_PREFIXES)}",
            file=str(path),
        )
    model.load_state_dict(loaded, strict=False)
    report.missing = sorted(set(target) - set(loaded))
    # RoPE's tables (EVA-02's `rope.freqs_cos`, ViTDet's `rope_win.*`, `blocks.N.attn.rope.*`) are
    # buffers computed from the grid, as ours are: skipped, as timm's filter skips them.
    report.unexpected = sorted(k for k in set(source) - used if "rope" not in k)
    log.info("loaded %s: %d tensors; resized: %s", path, len(loaded), report.resized or "none")
    if report.missing:
        log.warning("%s: missing (left as initialised): %s", path, ", ".join(report.missing))
    if report.unexpected:
        log.warning("%s: unexpected (not used): %s", path, ", ".join(report.unexpected))
    return report


def _check_width(t: Tensor, axis: int, dim: int, path: str | Path, key: str, ndim: int) -> None:
    if t.ndim != ndim:
        raise UserError(
            f"found shape {list(t.shape)}, {t.ndim} dimensions; this model expects {ndim} "
            f"(timm's layout): the checkpoint was made for another architecture",
            file=str(path),
            key=key,
        )
    if t.shape[axis] != dim:
        raise UserError(
            f"found shape {list(t.shape)}, width {t.shape[axis]}; this model expects width "
            f"{dim}: the checkpoint was made for another architecture",
            file=str(path),
            key=key,
        )


def _load_block(p: str, take, cat, put, target: dict[str, Tensor], path: str | Path) -> None:
    """Map one timm block `p` (e.g. `blocks.3.`) onto ours."""
    for name in ("norm1.weight", "norm1.bias", "norm2.weight", "norm2.bias"):
        put(p + name, take(p + name), p + name)
    for name in ("attn.norm.weight", "attn.norm.bias", "mlp.norm.weight", "mlp.norm.bias"):
        if p + name in target:
            put(p + name, take(p + name), p + name)
    # Attention input: fused qkv with q/v biases, or separate q/k/v projections.
    if (qkv := take(p + "attn.qkv.weight")) is not None:
        q_bias, v_bias = take(p + "attn.q_bias"), take(p + "attn.v_bias")
        qkv_bias = take(p + "attn.qkv.bias")
    else:
        qkv = cat([p + f"attn.{n}_proj.weight" for n in "qkv"])
        q_bias = _first(take(p + "attn.q_proj.bias"), take(p + "attn.q_bias"))
        v_bias = _first(take(p + "attn.v_proj.bias"), take(p + "attn.v_bias"))
        qkv_bias = None
    put(p + "attn.qkv.weight", qkv, p + "attn.qkv.weight")
    if qkv_bias is None and (q_bias is None) != (v_bias is None):  # one alone would be dropped
        found, lacking = ("q", "v") if v_bias is None else ("v", "q")
        raise UserError(
            f"a {found} bias without a {lacking} bias; EVA-02's attention has both (its key bias "
            "is zero): give both, or neither",
            file=str(path),
            key=p + f"attn.{found}_bias",
        )
    if qkv_bias is None and q_bias is not None and v_bias is not None:
        if q_bias.ndim != 1 or q_bias.shape != v_bias.shape:
            raise UserError(
                f"shape {list(v_bias.shape)} does not pack with the query bias "
                f"{list(q_bias.shape)} (a vector each): the checkpoint was made for another "
                "architecture",
                file=str(path),
                key=p + "attn.v_bias",
            )
        qkv_bias = torch.cat([q_bias, torch.zeros_like(q_bias), v_bias])
    put(p + "attn.qkv.bias", qkv_bias, p + "attn.q_bias")
    # MLP input: SwiGLU's separate gate and value layers pack into one (gate first).
    for suffix in ("weight", "bias"):
        fc1 = take(p + f"mlp.fc1.{suffix}")
        if fc1 is None:
            fc1 = cat([p + f"mlp.fc1_g.{suffix}", p + f"mlp.fc1_x.{suffix}"])
        put(p + f"mlp.fc1.{suffix}", fc1, p + f"mlp.fc1.{suffix}")
    # Outputs, with layer scale (EVA-01 style gamma_1/gamma_2) folded into them.
    for layer, gamma_key in (("attn.proj", "gamma_1"), ("mlp.fc2", "gamma_2")):
        weight, bias, gamma = (
            take(p + layer + ".weight"),
            take(p + layer + ".bias"),
            take(p + gamma_key),
        )
        if gamma is not None:
            width = target[p + layer + ".bias"].shape[0]
            if tuple(gamma.shape) != (width,):
                raise UserError(
                    f"shape {list(gamma.shape)} does not scale the {width} outputs of "
                    f"{p + layer}: the checkpoint was made for another architecture",
                    file=str(path),
                    key=p + gamma_key,
                )
            weight = None if weight is None else weight * gamma.unsqueeze(1)
            bias = None if bias is None else bias * gamma
        put(p + layer + ".weight", weight, p + layer + ".weight")
        put(p + layer + ".bias", bias, p + layer + ".bias")


def _first(*values: Tensor | None) -> Tensor | None:
    return next((v for v in values if v is not None), None)


__all__ = [
    "LoadReport",
    "all_finite",
    "load_eva02",
    "read_state_dict",
    "resize_patch_kernel",
    "resize_position_table",
]
