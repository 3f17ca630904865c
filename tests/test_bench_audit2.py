"""`sparsekit bench`, second audit: the CUDA device without an index, a `.pgf` plot without
LaTeX, the sweep's sensitivities (divided by the items the layers kept), a sweep of a recipe
whose strategy is not dense, whole names in the table, and duplicate recipes kept in order.

The detector is `tests/grid/micro.toml`: six views of a 4 x 12 token grid (48 tokens), two
ViT blocks, a 3-layer decoder.
"""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

import matplotlib
import pytest
import torch

from sparsekit.bench import measure as measure_module
from sparsekit.bench.sweep import sensitivity_rows
from sparsekit.commands.bench import print_table
from sparsekit.recipe import load_recipe

MICRO = Path(__file__).resolve().parent / "grid" / "micro.toml"


# --- the device -------------------------------------------------------------------------------


class _Built(Exception):
    """Raised where the first model would be built: the device it would go to."""

    def __init__(self, device: torch.device) -> None:
        super().__init__(str(device))
        self.device = device


@pytest.mark.parametrize(("name", "index"), [("cuda", 3), ("cuda:1", 1)])
def test_cuda_is_timed_on_the_current_gpu_and_cuda_n_on_gpu_n(
    monkeypatch, name: str, index: int
) -> None:
    """Before: `--device cuda` (the help's own example) reached `torch.cuda.set_device` without
    an index, which torch refuses (ValueError: "Expected a torch.device with a specified
    index"), a traceback on every GPU machine; and `cuda:1` stayed the process's current GPU
    after measuring (`cuda` then meant GPU 1 to whatever the process did next, as to
    `sparsekit.device.process_device`). Here torch's own `set_device` runs down to the driver
    call, which records the index it was given; the current GPU is made to be 3."""
    selected: list[int] = []
    monkeypatch.setattr(torch.cuda, "current_device", lambda: 3)
    monkeypatch.setattr(torch._C, "_cuda_setDevice", selected.append, raising=False)

    def build(recipe, checkpoint, device):
        raise _Built(device)

    monkeypatch.setattr(measure_module, "build_subject", build)
    with pytest.raises(_Built) as built:
        measure_module.measure(
            [load_recipe(MICRO)], repeats=1, warmup=0, device=name, progress=False
        )
    assert selected == [index, 3]  # made current, then the previous one again
    assert built.value.device == torch.device("cuda", index)


# --- the plot ---------------------------------------------------------------------------------


def test_a_pgf_plot_without_latex_is_refused_before_timing(cli, tmp_path: Path, monkeypatch):
    """Before: `.pgf` passed the check (matplotlib lists it), the sweep was timed, and the
    figure then failed in a RuntimeError traceback ("'xelatex' not found"). matplotlib writes
    .pgf by running `pgf.texsystem`; here PATH holds no program at all."""
    (tmp_path / "bin").mkdir()
    monkeypatch.setenv("PATH", str(tmp_path / "bin"))
    monkeypatch.setitem(matplotlib.rcParams, "pgf.texsystem", "xelatex")

    def timed(*args, **kwargs):
        raise AssertionError("the sweep was timed")

    monkeypatch.setattr(measure_module, "measure", timed)
    plot = tmp_path / "sweep.pgf"
    code, out, err = cli("bench", str(MICRO), "--sweep", "tokens", "--plot", str(plot))
    assert (code, out) == (2, "")
    assert err.splitlines() == [
        f"error: --plot: {str(plot)!r}: a .pgf figure needs xelatex, which this machine "
        "lacks; install it or end the file in .png, .pdf or .svg"
    ]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bin"]


# --- sensitivities ----------------------------------------------------------------------------


def sweep_row(kept: dict[str, float], backbone: float, decoder: float, total: float) -> dict:
    return {"latency_ms": {"backbone": backbone, "decoder": decoder, "total": total}, **kept}


def test_token_sensitivity_divides_by_the_tokens_the_blocks_left_out() -> None:
    """Before: divided by 0.9, the levels' difference; but 10% of 48 tokens keeps
    floor(4.8) = 4, so 1 - 4/48 = 91.67% of them were removed. Backbone 100 -> 40 ms saves
    60% of it: 60 / 91.67 = 65.5% (not 60 / 90 = 66.7%); total 200 -> 130 saves 35%: 38.2%
    (not 38.9%); decoder 50 -> 49 saves 2%: 2.2%."""
    rows = [
        sweep_row({"mkr": 1.0, "query_keep": 1.0}, 100.0, 50.0, 200.0),
        sweep_row({"mkr": 0.5, "query_keep": 1.0}, 70.0, 50.0, 165.0),
        sweep_row({"mkr": round(4 / 48, 4), "query_keep": 1.0}, 40.0, 49.0, 130.0),
    ]
    assert sensitivity_rows(rows, "tokens") == [
        "sensitivity of backbone latency to tokens: 65%",
        "sensitivity of decoder latency to tokens: 2%",
        "sensitivity of total latency to tokens: 38%",
    ]


def test_query_sensitivity_divides_by_the_queries_the_layers_left_out() -> None:
    """The query axis reads `query_keep` (the token keep ratio stays 1.0 there): decoder
    50 -> 20 ms saves 60% of it for 90% of the queries removed, 66.7%."""
    rows = [
        sweep_row({"mkr": 1.0, "query_keep": 1.0}, 100.0, 50.0, 200.0),
        sweep_row({"mkr": 1.0, "query_keep": 0.5}, 100.0, 35.0, 185.0),
        sweep_row({"mkr": 1.0, "query_keep": 0.1}, 100.0, 20.0, 170.0),
    ]
    assert sensitivity_rows(rows, "queries") == [
        "sensitivity of backbone latency to queries: 0%",
        "sensitivity of decoder latency to queries: 67%",
        "sensitivity of total latency to queries: 17%",
    ]


def test_a_sweep_that_removes_nothing_has_no_sensitivity() -> None:
    """One token a view: every level keeps it (at least one item is kept). Before: the
    latency noise divided by 0.9 was printed as a sensitivity."""
    rows = [sweep_row({"mkr": 1.0, "query_keep": 1.0}, 10.0, 5.0, 20.0)] * 2
    rows.append(sweep_row({"mkr": 1.0, "query_keep": 1.0}, 9.0, 5.0, 19.0))
    assert sensitivity_rows(rows, "tokens") == [
        f"sensitivity of {part} latency to tokens: undefined (the 10% level keeps every item "
        "of this detector)"
        for part in ("backbone", "decoder", "total")
    ]


def test_a_sweep_of_a_random_recipe_warns_and_prints_its_rows_sensitivities(
    cli, random_recipe: Path, tmp_path: Path
) -> None:
    """Before: the recipe's own strategy was replaced without a word (its rows named
    `micro-random-tokens-...`, strategy random at the sweep's levels). The sensitivities are
    those of the printed rows: saved fraction of each part over the tokens removed."""
    plot = tmp_path / "sweep.png"
    code, out, err = cli(
        "bench", str(random_recipe), "--sweep", "tokens", "--json", "--plot", str(plot),
        "--repeats", "1", "--warmup", "0",
    )  # fmt: skip
    assert code == 0
    said = err.splitlines()  # with --json, stdout holds the JSON lines alone
    assert said[0] == (
        f"warning: {random_recipe}: --sweep thins the tokens of this recipe's detector at "
        "random; its strategy 'random' is not used"
    )
    rows = [json.loads(line) for line in out.splitlines()]
    assert [r["name"] for r in rows] == [f"micro-random-tokens-{p}%" for p in (100, 50, 10)]
    assert [r["strategy"] for r in rows] == ["random"] * 3
    # Dropped before block 0: floor(level * 48) of 48 tokens in both blocks.
    assert [r["mkr"] for r in rows] == [1.0, 0.5, round(4 / 48, 4)]
    removed = 1.0 - round(4 / 48, 4)
    full, low = rows[0]["latency_ms"], rows[2]["latency_ms"]
    assert said[1:4] == [
        f"sensitivity of {part} latency to tokens: "
        f"{100 * (full[part] - low[part]) / full[part] / removed:.0f}%"
        for part in ("backbone", "decoder", "total")
    ]
    assert said[4:] == [f"plot: {plot}"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["random.toml", "sweep.png"]


# --- the table and the lines ------------------------------------------------------------------


def test_the_table_shows_whole_names() -> None:
    """Before: names were cut to 28 characters, so a sweep of a recipe named
    `tiny-store3d-1_10-finetuned` printed three rows named `tiny-store3d-1_10-finetuned-`."""

    def row(name: str, total: float) -> dict:
        return {
            "name": name, "strategy": "random", "tkr": 1.0, "mkr": 1.0, "query_keep": 1.0,
            "latency_ms": {"backbone": 1.0, "decoder": 1.0, "total": total, "strategy": 0.0},
            "gflops": {"backbone": 1.0, "decoder": 1.0, "total": 2.0},
            "buffer_bytes": 0, "peak_mem_bytes": 0, "repeats": 1, "threads": 1,
            "device": "cpu",
        }  # fmt: skip

    names = [f"tiny-store3d-1_10-finetuned-tokens-{p}%" for p in (100, 50, 10)]
    with contextlib.redirect_stdout(io.StringIO()) as out:
        print_table([row(n, 10.0) for n in names])
    lines = out.getvalue().splitlines()
    assert [line.split()[0] for line in lines[1:4]] == names
    # The columns stay aligned: the strategy starts where the header's does.
    column = lines[0].index("strategy")
    assert [line[column:].split()[0] for line in lines[1:4]] == ["random"] * 3


def test_a_recipe_given_twice_is_timed_twice_in_the_order_given(cli, random_recipe: Path):
    code, out, _ = cli(
        "bench", str(random_recipe), str(MICRO), str(random_recipe), "--json",
        "--repeats", "1", "--warmup", "0",
    )  # fmt: skip
    assert code == 0
    rows = [json.loads(line) for line in out.splitlines()]
    assert [r["recipe"] for r in rows] == [str(random_recipe), str(MICRO), str(random_recipe)]
    assert [r["strategy"] for r in rows] == ["random", "dense", "random"]
    fixed = ("tkr", "mkr", "query_keep", "gflops", "buffer_bytes", "peak_mem_bytes")
    assert {k: rows[0][k] for k in fixed} == {k: rows[2][k] for k in fixed}
    for r in rows:
        assert set(r["latency_ms"]) >= {"backbone", "decoder", "total"}
        assert all(isinstance(v, float) for v in r["latency_ms"].values())
        assert set(r["gflops"]) == {"backbone", "decoder", "total"}
        assert all(isinstance(r[k], int) for k in ("buffer_bytes", "peak_mem_bytes", "repeats"))
        # No --threads: the count in force in this process, reported as it is.
        assert (r["repeats"], r["threads"], r["device"]) == (1, torch.get_num_threads(), "cpu")
