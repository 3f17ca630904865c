"""`sparsekit bench` against definitions: FLOPs counted by hand part by part, keep ratios,
buffer bytes, the order of the passes and rounds, threads, checkpoints and sweeps.

The detector is `tests/grid/micro.toml` without its centre head (`image_queries = 0`): six
views of 64 x 192 px (a 4 x 12 token grid, 48 tokens, three 4 x 4 windows per view), a
32-wide ViT of two blocks (block 0 windowed, block 1 global, 2 heads, MLP 128, conv stem),
one 32-channel pyramid level, and a 3-layer decoder of 30 queries (20 anchors + 10
propagated), 32 wide, 2 heads, FFN 64, 2 points per query in 2 view slots, 10 memory keys.
"""

from __future__ import annotations

import json
import statistics
from pathlib import Path

import torch
from torch import nn

from sparsekit.bench import measure as measure_module
from sparsekit.recipe import load_recipe
from sparsekit.sparsity import SiteContext, SparsityState, Stream
from sparsekit.sparsity.strategy import Strategy, StrategyConfig

MICRO = Path(__file__).resolve().parent / "grid" / "micro.toml"
VIEWS, TOKENS, DIM, HEADS, MLP = 6, 48, 32, 2, 128
QUERIES, MEMORY_KEYS, D, FFN, CLASSES, BOX = 30, 10, 32, 64, 10, 10
POINTS, SLOTS = 2, 2


def write_recipe(tmp_path: Path, name: str, strategy: str = "") -> Path:
    path = tmp_path / f"{name}.toml"
    path.write_text(
        f'base = "{MICRO.as_posix()}"\nname = "{name}"\n\n[model.decoder]\nimage_queries = 0\n'
        + strategy
    )
    return path


RANDOM = """
[strategy]
name = "random"
tkr = 0.5
buffer = "{buffer}"

[strategy.tokens]
layers = [1]
ratios = [0.5]

[strategy.queries]
enabled = {queries}
layers = [1]
ratios = [0.5]
"""


# --- the hand count: 2 FLOPs (multiply, add) per multiply-accumulate -------------------------


def linear(rows: int, fan_in: int, fan_out: int) -> int:
    return 2 * rows * fan_in * fan_out


def attention(groups: int, heads: int, queries: int, keys: int, head_dim: int) -> int:
    """`q @ k^T` and `softmax @ v` of every head of every group."""
    return 2 * (2 * groups * heads * queries * keys * head_dim)


def conv(out_elements: int, c_in: int, kernel: int) -> int:
    return 2 * out_elements * c_in * kernel * kernel


def stem() -> int:
    """Stride-2 3x3 convolutions 3->16->16->16->32 (64x192 -> 4x12), then a 1x1 32->32."""
    sizes = [(16, 32 * 96, 3), (16, 16 * 48, 16), (16, 8 * 24, 16), (32, 4 * 12, 16)]
    total = sum(conv(VIEWS * c_out * cells, c_in, 3) for c_out, cells, c_in in sizes)
    return total + conv(VIEWS * DIM * TOKENS, DIM, 1)


def block(kept: int, windows: int | None) -> int:
    """One ViT block on `kept` tokens per view: projections, MLP and attention either in
    `windows` full windows per view or globally."""
    rows = VIEWS * kept
    dense = linear(rows, DIM, 3 * DIM) + linear(rows, DIM, DIM)
    dense += linear(rows, DIM, MLP) + linear(rows, MLP, DIM)
    if windows is None:
        return dense + attention(VIEWS, HEADS, kept, kept, DIM // HEADS)
    per = kept // windows
    return dense + attention(VIEWS * windows, HEADS, per, per, DIM // HEADS)


def point_embedding(rows: int) -> int:
    return linear(rows, 3 * (D // 2), D) + linear(rows, D, D)


def decoder_layer(q: int) -> int:
    """Position embedding of the refs, self-attention with the memory as extra keys,
    deformable cross-attention (its linear layers and the two camera projections of every
    point; the bilinear sampling counts nothing), FFN, classification and box heads."""
    keys = q + MEMORY_KEYS
    self_attn = linear(q, D, D) + 2 * linear(keys, D, D) + linear(q, D, D)
    self_attn += attention(1, HEADS, q, keys, D // HEADS)
    cross = linear(q, D, POINTS * 3) + linear(q, D, HEADS * VIEWS * POINTS) + linear(q, D, D)
    cross += 2 * (2 * VIEWS * q * POINTS * 3 * 3)  # rotation, then intrinsics, per view
    ffn = linear(q, D, FFN) + linear(q, FFN, D)
    heads = 2 * (2 * linear(q, D, D)) + linear(q, D, CLASSES) + linear(q, D, BOX)
    return point_embedding(q) + self_attn + cross + ffn + heads


def outside_parts() -> int:
    """Pyramid (1x1 and 3x3 32->32), query anchors' embedding, the memory's motion layer
    (newest and older entries), the older entries' position embedding, and the memory's 3x3
    rotations of reference points and velocities: its 20 slots into the frame on reading, the
    10 pushed queries out of it."""
    fpn = conv(VIEWS * D * TOKENS, DIM, 1) + conv(VIEWS * D * TOKENS, D, 3)
    motion = linear(2 * MEMORY_KEYS, 3, 2 * D)
    moves = 2 * (2 * (2 * MEMORY_KEYS) * 3 * 3) + 2 * (2 * MEMORY_KEYS * 3 * 3)
    return fpn + point_embedding(QUERIES) + motion + point_embedding(MEMORY_KEYS) + moves


def counted(row: dict) -> dict[str, int]:
    return {k: round(v * 1e9) for k, v in row["gflops"].items()}


def bench(recipes: list[Path], **kw) -> list[dict]:
    kw = {"repeats": 1, "warmup": 0, "progress": False} | kw
    return measure_module.measure([load_recipe(p) for p in recipes], **kw)


# --- FLOPs ------------------------------------------------------------------------------------


def test_dense_flops_are_the_hand_count_part_by_part(tmp_path: Path) -> None:
    """Before: GFLOPs rounded to 3 decimals; the decoder's 3.2 MFLOPs read 0.003."""
    (row,) = bench([write_recipe(tmp_path, "dense")])
    backbone = stem() + block(TOKENS, windows=3) + block(TOKENS, windows=None)
    decoder = 3 * decoder_layer(QUERIES)
    assert counted(row) == {
        "backbone": backbone,
        "decoder": decoder,
        "total": backbone + decoder + outside_parts(),
    }
    assert (row["mkr"], row["query_keep"], row["buffer_bytes"]) == (1.0, 1.0, 0)


def test_random_flops_are_those_of_the_tokens_and_queries_kept(tmp_path: Path) -> None:
    """Half of the tokens before the global block 1, half of the queries before decoder
    layer 1 (dropped): `floor(0.5 * 48) = 24` tokens, `floor(0.5 * 30) = 15` queries."""
    path = write_recipe(tmp_path, "random", RANDOM.format(buffer="drop", queries="true"))
    (row,) = bench([path])
    backbone = stem() + block(TOKENS, windows=3) + block(24, windows=None)
    decoder = decoder_layer(QUERIES) + 2 * decoder_layer(15)
    assert counted(row) == {
        "backbone": backbone,
        "decoder": decoder,
        "total": backbone + decoder + outside_parts(),
    }
    # The kept fractions per layer, averaged: tokens (48 + 24) / 2 of 48, queries
    # (30 + 15 + 15) / 3 of 30.
    assert row["mkr"] == 0.75
    assert row["query_keep"] == round(2 / 3, 4)


class HistoryScorer(Strategy):
    """Scores the tokens at block 0 with a 32 -> 8 linear layer, on frames whose temporal
    memory holds an entry (ToC3D's guided scorer works only then), and keeps them all."""

    def __init__(self, config: StrategyConfig, spec) -> None:
        super().__init__(config, spec)
        self.score = nn.Linear(DIM, 8)

    def enter(self, stream: Stream, ctx: SiteContext, state: SparsityState) -> Stream:
        if ctx.kind == "backbone" and ctx.layer == 0 and bool(ctx.memory.valid.any()):
            self.score(stream.x)
        return super().enter(stream, ctx, state)


def test_flops_are_counted_on_a_streaming_frame_not_on_a_scene_s_first(
    tmp_path: Path, monkeypatch
) -> None:
    """Before: the counted pass was the scene's first frame (an empty memory), whose paths
    the timed frames never take: the history scorer's FLOPs were missing."""
    built = measure_module.build_detector

    def build(recipe):
        detector = built(recipe)
        detector.strategy = HistoryScorer(StrategyConfig(), detector.spec)
        return detector

    monkeypatch.setattr(measure_module, "build_detector", build)
    (row,) = bench([write_recipe(tmp_path, "history")])
    scorer = linear(VIEWS * TOKENS, DIM, 8)
    dense = stem() + block(TOKENS, windows=3) + block(TOKENS, windows=None)
    assert counted(row)["backbone"] == dense + scorer


# --- buffers ----------------------------------------------------------------------------------


def test_buffer_bytes_are_every_byte_the_store_buffer_holds(tmp_path: Path) -> None:
    """Before: the features alone (18,432 bytes), not the indices and grid positions stored
    with them. 24 tokens of each of 6 views: 32 fp32 features, an int64 index and an int64
    (row, col) position each."""
    path = write_recipe(tmp_path, "store", RANDOM.format(buffer="store", queries="false"))
    (row,) = bench([path])
    assert row["buffer_bytes"] == VIEWS * 24 * (DIM * 4 + 8 + 2 * 8)
    assert row["query_keep"] == 1.0


# --- rounds -----------------------------------------------------------------------------------


def test_timed_rounds_alternate_the_recipes_and_leave_every_untimed_pass_out(
    tmp_path: Path, monkeypatch
) -> None:
    """Every forward is a stub that logs its recipe and whether a timed round made it; an
    untimed one takes 1000 s, so any that leaked into a median would show."""
    calls: list[tuple[str, bool]] = []
    timing = {"on": False}
    record = measure_module.Subject.record

    def timed_record(self, device):
        timing["on"] = True
        try:
            record(self, device)
        finally:
            timing["on"] = False

    def forward(self, device):
        seconds = float(len(calls) + 1) if timing["on"] else 1000.0
        calls.append((self.recipe.name, timing["on"]))
        self.timer.seconds = {"backbone": seconds / 4, "decoder": seconds / 2}
        self.hooks.seconds = seconds / 8
        self.frame += 1
        self.last_state = SparsityState()
        return seconds

    monkeypatch.setattr(measure_module.Subject, "record", timed_record)
    monkeypatch.setattr(measure_module.Subject, "forward", forward)
    a, b = write_recipe(tmp_path, "a"), write_recipe(tmp_path, "b")
    rows = bench([a, b], repeats=3, warmup=2)
    timed = [name for name, on in calls if on]
    untimed = [name for name, on in calls if not on]
    assert timed == ["a", "b"] * 3
    assert untimed[-4:] == ["a", "b"] * 2  # the warm-up rounds, interleaved too
    assert calls.index(("a", True)) == len(untimed)  # every untimed pass came first
    for row, name in zip(rows, "ab", strict=True):
        seconds = [i + 1.0 for i, (n, on) in enumerate(calls) if on and n == name]
        ms = 1000 * statistics.median(seconds)
        assert row["latency_ms"] == {
            "total": ms,
            "backbone": ms / 4,
            "decoder": ms / 2,
            "strategy": ms / 8,
        }
        assert row["repeats"] == 3


def test_bench_threads_hold_while_measuring_and_are_restored_after(cli) -> None:
    """Before: `--threads` stayed set in the process after the command returned."""
    before = torch.get_num_threads()
    other = 1 if before != 1 else 2
    code, out, _ = cli(
        "bench", str(MICRO), "--json", "--repeats", "1", "--warmup", "0", "--threads", str(other)
    )
    assert code == 0 and json.loads(out)["threads"] == other
    assert torch.get_num_threads() == before


# --- command line -----------------------------------------------------------------------------


def test_a_checkpoint_that_does_not_fit_one_recipe_names_that_recipe(cli, tmp_path: Path) -> None:
    """Before: the line named the checkpoint and the key, not which of the recipes it was."""
    from sparsekit.train.build import build_detector

    ckpt = tmp_path / "micro.pt"
    torch.save({"model": build_detector(load_recipe(MICRO)).state_dict()}, ckpt)
    wide = tmp_path / "wide.toml"
    wide.write_text(f'base = "{MICRO.as_posix()}"\n\n[model]\nfpn_dim = 64\n')
    code, _, err = cli("bench", str(MICRO), str(wide), "--checkpoint", str(ckpt), "--repeats", "1")
    line = err.splitlines()[-1]
    assert code == 2
    assert line.startswith(f"error: {ckpt}: fpn.stages.0.1.weight: checkpoint shape [32, 32")
    assert line.endswith(f"(loading it into the model of {wide})")


def test_token_sweep_rows_sensitivities_and_plot(cli, tmp_path: Path) -> None:
    plot = tmp_path / "sweep.png"
    code, out, err = cli(
        "bench", str(MICRO), "--sweep", "tokens", "--repeats", "1", "--warmup", "0", "--json",
        "--plot", str(plot),
    )  # fmt: skip
    assert code == 0
    # stdout holds the JSON lines alone; the sensitivities and the plot's path go to stderr.
    rows = [json.loads(line) for line in out.splitlines()]
    said = [line for line in err.splitlines() if line.startswith(("sensitivity", "plot:"))]
    assert [r["name"] for r in rows] == [f"micro-tokens-{p}%" for p in (100, 50, 10)]
    # Thinned before block 0, dropped: floor(level * 48) of 48 tokens in both blocks.
    assert [r["mkr"] for r in rows] == [1.0, 0.5, round(4 / 48, 4)]
    assert [r["query_keep"] for r in rows] == [1.0, 1.0, 1.0]
    backbone = [r["gflops"]["backbone"] for r in rows]
    assert backbone[0] > backbone[1] > backbone[2]
    assert [r["gflops"]["decoder"] for r in rows] == [rows[0]["gflops"]["decoder"]] * 3
    assert [line.split(":")[0] for line in said[:3]] == [
        f"sensitivity of {part} latency to tokens" for part in ("backbone", "decoder", "total")
    ]
    assert said[3:] == [f"plot: {plot}"]
    assert plot.read_bytes().startswith(b"\x89PNG")


# --- peak memory ------------------------------------------------------------------------------


def test_cpu_peak_memory_is_weights_plus_the_most_live_operator_outputs(monkeypatch) -> None:
    """On the CPU: the storages that operators made and that are still alive, at their most,
    plus the weights; a view adds nothing, a tensor made before the pass nothing. Before, a
    machine with CUDA took the CUDA allocator's peak even for a CPU run (here CUDA is made to
    look present: its calls would raise on this machine)."""
    from sparsekit.bench.memory import peak_forward_bytes

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    model = nn.Linear(100, 50)
    w = torch.ones(100, 50)

    def run() -> None:
        x = torch.ones(1000, 100)  # 400,000 bytes live
        y = x @ w  # + 200,000
        del x  # 200,000
        z = torch.ones(2000, 100)  # + 800,000: the peak, 1,000,000
        assert y[:10].shape == z[:10].shape[:1] + (50,)  # views: no new storage

    weights = (100 * 50 + 50) * 4
    assert peak_forward_bytes(model, run, torch.device("cpu")) == weights + 1_000_000
