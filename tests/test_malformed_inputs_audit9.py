"""Malformed input, ninth audit: sizes no detector has (a width torch cannot count, a depth
that takes hours to build, weights beyond any memory), a grid row too long for its runs'
folders, EVA-02 checkpoints whose pieces do not pack or hold no floating-point weights, a
learning rate that blows the weights up, and a store3d, toc3d or relevance value whose
arithmetic overflows. Every case exits with 2 and prints one `error:` line naming the file or
option, the key, the bad value and what is valid, before the work it would spoil, and leaves
no run folder behind."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from malformed import MICRO, grid_file, refused
from safetensors.torch import save_file


def train_args(tmp_path: Path, *sets: str) -> list[str]:
    """`train MICRO --out tmp/run` with a cache of its own and `sets` (not train.threads: set
    in this process, it would hold for the tests after)."""
    sets = (f"data.cache_dir={tmp_path / 'cache'}", *sets)
    return ["train", str(MICRO), "--out", str(tmp_path / "run")] + [
        a for s in sets for a in ("--set", s)
    ]


# --- sizes no detector has ------------------------------------------------------------------


@pytest.mark.parametrize(
    ("setting", "key", "message"),
    [
        # Before: a traceback from torch ("Storage size calculation overflowed").
        ("model.vit.dim=1000000000000", "model.vit.dim", "1000000000000 is beyond any detector"),
        ("model.vit.depth=100000", "model.vit.depth", "100000 is beyond any detector"),
        ("model.decoder.layers=5000", "model.decoder.layers", "5000 is beyond any detector"),
        ("model.fpn_dim=1000000000", "model.fpn_dim", "1000000000 is beyond any detector"),
        # Before: passed `check` (the meta device allocates nothing), to fail when trained.
        (
            "model.decoder.num_init_queries=10000000000000",
            "model.decoder.num_init_queries",
            "10000000000000 is beyond any detector",
        ),
        (
            "model.vit.pos_grid=[100000000, 4]",
            "model.vit.pos_grid",
            "[100000000, 4] is beyond any detector",
        ),
        (
            "model.vit.mlp_ratio=1e308",
            "model.vit.mlp_ratio",
            "1e+308 gives the MLP a hidden width of inf (dim 32 times the ratio), beyond any "
            "detector",
        ),
    ],
)
def test_a_model_size_beyond_any_detector_is_named_before_it_is_built(cli, setting, key, message):
    line = refused(cli, "check", str(MICRO), "--set", setting)
    assert line.startswith(f"error: {MICRO} (--set {setting}): {key}: {message}")
    assert "use at most" in line or "use a ratio of at most" in line


def test_a_detector_whose_weights_fit_no_memory_is_one_line(cli):
    # Every size within bounds; the position table alone would take 256 TiB.
    sets = ["model.vit.dim=16384", "model.vit.mlp_ratio=1", 'model.vit.stem="patch"']
    sets += ["model.vit.pos_grid=[65536, 65536]"]
    args = ["bench", str(MICRO), "--repeats", "1", "--warmup", "0"]
    line = refused(cli, *args, *[a for s in sets for a in ("--set", s)])
    assert line.startswith(f"error: {MICRO}: model: the detector's weights do not fit in memory (")
    assert line.endswith("; use smaller widths, depths or query counts")


@pytest.mark.parametrize(
    ("setting", "key", "message"),
    [
        # Before: a traceback in the first training step (OverflowError, ZeroDivisionError).
        (
            "strategy.attn_sigma=1e308",
            "strategy.attn_sigma",
            "1e+308 is outside [0.01, 10000] tokens; use e.g. 2, or 0 to score tokens by "
            "content alone",
        ),
        (
            "strategy.attn_sigma=1e-200",
            "strategy.attn_sigma",
            "1e-200 is outside [0.01, 10000] tokens; use e.g. 2, or 0 to score tokens by "
            "content alone",
        ),
        (
            "strategy.d_min=1e308",
            "strategy.d_min",
            "1e+308 is beyond any map; give metres of at most 1,000,000, e.g. 1.2",
        ),
        # Before: blamed on strategy.name when built, after `check` had passed it.
        (
            "strategy.attn_dim=1000000000000",
            "strategy.attn_dim",
            "1000000000000 is beyond any detector; use at most 65,536",
        ),
    ],
)
def test_a_store3d_value_whose_arithmetic_overflows_is_refused(cli, setting, key, message):
    line = refused(cli, "check", str(MICRO), "--set", "strategy.name=store3d", "--set", setting)
    assert line == f"error: {MICRO} (--set {setting}): {key}: {message}"


def test_a_toc3d_history_beyond_any_detector_is_refused(cli):
    setting = "strategy.history=1000000000000"
    sets = ["strategy.name=toc3d", "strategy.tkr=0.5", setting]
    line = refused(cli, "check", str(MICRO), *[a for s in sets for a in ("--set", s)])
    assert line == (
        f"error: {MICRO} (--set {setting}): strategy.history: 1000000000000 is beyond any "
        "detector; use at most 65,536"
    )


def test_a_relevance_margin_beyond_any_map_is_refused_before_any_scene(cli, tmp_path):
    out = tmp_path / "rel"
    # Before: accepted, with overflow warnings from the distances and the plot.
    line = refused(cli, "relevance", str(MICRO), "--out", str(out), "--margin", "1e308")
    assert line == (
        "error: --margin: 1e+308 is not a margin; use a finite number of metres >= 0, at most "
        "1,000,000, e.g. 1.2"
    )
    assert not out.exists()


# --- a grid row too long for its runs' folders ------------------------------------------------


def test_a_row_name_too_long_for_its_run_folders_is_refused_before_pretraining(cli, tmp_path):
    name = "a" * 300
    grid = grid_file(tmp_path, rows=f'[[rows]]\nname = "{name}"\n')
    out = tmp_path / "out"
    # Before: a traceback (File name too long) once the pre-training had run.
    line = refused(cli, "grid", grid, "--out", str(out), "--quiet")
    assert line == (
        f"error: {grid}: rows[0].name: 'aaaaaaaaaaaaaaaaaaaa'... is 300 characters long, too "
        "long for its runs' folder names (NAME-sSEED); use at most 243"
    )
    assert not out.exists()


def test_the_longest_row_name_still_lists(cli, tmp_path):
    grid = grid_file(tmp_path, rows=f'[[rows]]\nname = "{"a" * 243}"\n')
    code, out, err = cli("grid", grid, "--list")
    assert code == 0, err
    assert f"{'a' * 243}-s0" in out


# --- EVA-02 checkpoints (train.backbone_init) -------------------------------------------------


@pytest.mark.parametrize(
    ("tensors", "key", "message"),
    [
        # Before: a traceback from torch.cat or a broadcast, after the data was generated.
        (
            {
                "blocks.0.attn.q_proj.weight": torch.ones(32, 32),
                "blocks.0.attn.k_proj.weight": torch.ones(32, 16),
                "blocks.0.attn.v_proj.weight": torch.ones(32, 32),
            },
            "blocks.0.attn.k_proj.weight",
            "shape [32, 16] does not pack with blocks.0.attn.q_proj.weight [32, 32] into one "
            "tensor: the checkpoint was made for another architecture",
        ),
        (
            {
                "blocks.0.mlp.fc1_g.weight": torch.ones(64, 32),
                "blocks.0.mlp.fc1_x.weight": torch.ones(64, 16),
            },
            "blocks.0.mlp.fc1_x.weight",
            "shape [64, 16] does not pack with blocks.0.mlp.fc1_g.weight [64, 32] into one "
            "tensor: the checkpoint was made for another architecture",
        ),
        (
            {"blocks.0.attn.proj.weight": torch.ones(32, 32), "blocks.0.gamma_1": torch.ones(5)},
            "blocks.0.gamma_1",
            "shape [5] does not scale the 32 outputs of blocks.0.attn.proj: the checkpoint was "
            "made for another architecture",
        ),
        (
            {"blocks.0.attn.proj.weight": torch.ones(32, 32), "blocks.0.gamma_1": torch.ones(())},
            "blocks.0.gamma_1",
            "shape [] does not scale the 32 outputs of blocks.0.attn.proj: the checkpoint was "
            "made for another architecture",
        ),
        (
            {"pos_embed": torch.ones(48, 32)},
            "pos_embed",
            "found shape [48, 32], 2 dimensions; this model expects 3 (timm's layout): the "
            "checkpoint was made for another architecture",
        ),
        # Before: cast to float and trained from, without a word.
        (
            {"pos_embed": torch.ones(1, 48, 32, dtype=torch.int8)},
            "pos_embed",
            "dtype torch.int8 holds no weights; give a checkpoint of floating-point weights "
            "(float32, float16 or bfloat16)",
        ),
        (
            {"blocks.0.norm1.weight": torch.ones(32, dtype=torch.bool)},
            "blocks.0.norm1.weight",
            "dtype torch.bool holds no weights; give a checkpoint of floating-point weights "
            "(float32, float16 or bfloat16)",
        ),
        # Before: counted as used, then dropped without a word.
        (
            {
                "blocks.0.attn.qkv.weight": torch.ones(96, 32),
                "blocks.0.attn.q_bias": torch.ones(32),
            },
            "blocks.0.attn.q_bias",
            "a q bias without a v bias; EVA-02's attention has both (its key bias is zero): give "
            "both, or neither",
        ),
    ],
    ids=["qkv", "swiglu", "gamma", "scalar-gamma", "flat-pos-embed", "int8", "bool", "q-bias"],
)
def test_a_backbone_init_that_does_not_load_is_named_with_its_tensor(
    cli, tmp_path, tensors, key, message
):
    path = tmp_path / "eva02.safetensors"
    save_file(tensors, str(path))
    line = refused(cli, *train_args(tmp_path, f"train.backbone_init={path}"))
    assert line == f"error: {path}: {key}: {message}"
    assert not (tmp_path / "run").exists()


def test_a_backbone_init_that_cannot_be_read_says_what_would_be(cli, tmp_path):
    path = tmp_path / "eva02.safetensors"
    path.write_bytes(b"")
    line = refused(cli, *train_args(tmp_path, f"train.backbone_init={path}"))
    assert line == (
        f"error: {path}: cannot read checkpoint (SafetensorError: Error while deserializing "
        "header: header too small); give a .safetensors or .pth file of EVA-02 weights in "
        "timm's layout"
    )


# --- sizes of the synthetic world -----------------------------------------------------------


@pytest.mark.parametrize(
    ("setting", "key", "most"),
    [
        ("data.train_scenes=1000000000000", "data.train_scenes", "100,000"),
        ("data.val_scenes=100001", "data.val_scenes", "100,000"),
        ("data.frames_per_scene=10001", "data.frames_per_scene", "10,000"),
    ],
)
def test_a_synthetic_world_larger_than_any_dataset_is_refused_by_check(cli, setting, key, most):
    # Before: accepted, and generated scene by scene for weeks before anything failed.
    line = refused(cli, "check", str(MICRO), "--set", setting)
    value = setting.split("=")[1]
    assert line == (
        f"error: {MICRO} (--set {setting}): {key}: {value} is beyond any dataset; use at most "
        f"{most}"
    )


def test_a_merge_source_whose_results_file_is_a_folder_says_so(cli, tmp_path):
    (tmp_path / "shard" / "results.jsonl").mkdir(parents=True)
    out = tmp_path / "merged"
    line = refused(cli, "grid", "--merge", str(tmp_path / "shard"), "--out", str(out))
    assert line == (
        f"error: {tmp_path / 'shard'}: results.jsonl is no file; give output folders of "
        "`sparsekit grid`"
    )


# --- a learning rate that blows the weights up ----------------------------------------------


def test_an_update_that_leaves_the_weights_not_finite_stops_with_one_line(cli, tmp_path):
    # Before: the loss of step 1 was finite, the update was not, and step 2's matching raised
    # a traceback (linear_sum_assignment: "matrix contains invalid numeric entries").
    line = refused(cli, *train_args(tmp_path, "train.lr=1e308", "train.steps=2"))
    assert line == (
        f"error: {tmp_path / 'run'}: weights: the weights are not finite after step 1 (updated "
        "at lr 1e+308); no checkpoint was written before; lower train.lr"
    )
    assert not (tmp_path / "run" / "last.pt").exists()


def test_weights_an_update_spoiled_between_checkpoints_stop_the_next_step_with_one_line(
    cli, tmp_path
):
    # No checkpoint after step 1 to check them: step 2's forward meets them first, and its
    # matching refuses the NaN costs they give.
    sets = ("train.lr=1e308", "train.steps=3", "train.checkpoint_every=100")
    line = refused(cli, *train_args(tmp_path, *sets))
    assert line == (
        f"error: {tmp_path / 'run'}: weights: the weights are not finite after step 1 (updated "
        "at lr 1e+308); no checkpoint was written before; lower train.lr"
    )
    assert not (tmp_path / "run" / "last.pt").exists()


def test_weights_that_an_update_spoils_later_are_not_checkpointed(cli, tmp_path, monkeypatch):
    real = torch.optim.AdamW.step
    calls = {"n": 0}

    def spoiling(self, *args, **kwargs):
        result = real(self, *args, **kwargs)
        calls["n"] += 1
        if calls["n"] == 3:
            with torch.no_grad():
                self.param_groups[0]["params"][0].fill_(float("inf"))
        return result

    monkeypatch.setattr(torch.optim.AdamW, "step", spoiling)
    line = refused(cli, *train_args(tmp_path, "train.steps=4"))
    last = tmp_path / "run" / "last.pt"
    assert line.startswith(f"error: {tmp_path / 'run'}: weights: the weights are not finite")
    assert "after step 3 (updated at lr " in line
    assert line.endswith(f"); the last good checkpoint is {last}; lower train.lr")
    kept = torch.load(last, weights_only=True)
    assert kept["position"]["step"] == 2
    assert all(torch.isfinite(v).all() for v in kept["model"].values() if v.is_floating_point())
