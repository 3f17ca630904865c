"""`sparsekit relevance`'s outputs, audited: labels.json, distances.npy, cdf.png, summary.json.

The split is replaced by hand-made scenes whose corridor distances are known by construction
(the geometry itself is audited in `test_corridor_geometry_audit*.py`): the ego is parked at
the origin, its box `EGO_SIZE` = 4.08 x 1.73 m centred there (y within +-0.865 m), and each
agent is a 4 x 2 m box parked at x = 0, y = 1.865 + g, so the gap between the two boxes, and
so between their corridors, is g metres (an agent at y = 0.5 overlaps the ego: distance 0).
Every expectation is restated here: relevant = distance <= d_min (SToRe3D eq. 2); d_min is
proposed as a percentile of the distances over the split (the supplement's 10th), NaN ones,
agents without any pose and so without a corridor, left out of the distribution and never
relevant; numpy's default percentile interpolates linearly between order statistics.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

import sparsekit.commands.relevance as relevance
import sparsekit.data.loader as loader
import sparsekit.eval.relevance as eval_relevance
from sparsekit.data.scene import SceneRecord

MICRO = Path(__file__).resolve().parents[1] / "train" / "micro.toml"
STEPS = 11
OVERLAP = "overlap"  # an agent at y = 0.5: its box meets the ego's, distance 0


def scene(name: str, frames: list[tuple[str, list]]) -> SceneRecord:
    """One scene of parked agents; each frame `(sample token, agents)`, an agent a gap g in
    metres (the box at y = 1.865 + g), OVERLAP, ("nan",) for no pose at all, or ("now", g)
    for a pose now and none after."""
    f = len(frames)
    boxes, futures = [], []
    for _, agents in frames:
        rows, fut = [], []
        for a in agents:
            traj = np.zeros((STEPS, 3))
            if a == OVERLAP:
                traj[:, 1] = 0.5
            elif isinstance(a, tuple) and a[0] == "nan":
                traj[:] = np.nan
            elif isinstance(a, tuple) and a[0] == "now":
                traj[:, 1] = 1.865 + a[1]
                traj[1:] = np.nan
            else:
                traj[:, 1] = 1.865 + a
            y = 0.0 if np.isnan(traj[0, 1]) else traj[0, 1]
            rows.append([0.0, y, 0.0, 4.0, 2.0, 1.5, 0.0, 0.0, 0.0])
            fut.append(traj)
        boxes.append(np.array(rows, dtype=np.float32).reshape(-1, 9))
        futures.append(np.array(fut, dtype=np.float32).reshape(-1, STEPS, 3))
    m = [len(b) for b in boxes]
    return SceneRecord(
        name=name,
        token=f"{name}-token",
        sample_tokens=[t for t, _ in frames],
        timestamps=np.arange(f) * 0.5,
        ego_pose=np.tile(np.eye(4), (f, 1, 1)),
        intrinsics=np.tile(np.eye(3), (f, 1, 1, 1)),
        extrinsics=np.tile(np.eye(4), (f, 1, 1, 1)),
        camera_names=("CAM_FRONT",),
        image_paths=[["/nonexistent.jpg"] for _ in range(f)],
        boxes=boxes,
        labels=[np.zeros(k, dtype=np.int64) for k in m],
        attributes=[[""] * k for k in m],
        num_pts=[np.ones(k, dtype=np.int64) for k in m],
        visibility=[np.full(k, 4, dtype=np.int64) for k in m],
        instance=[np.arange(k, dtype=np.int64) for k in m],
        future=futures,
        ego_future=np.zeros((f, STEPS, 3), dtype=np.float32),
    )


# Samples in scene and frame order, tokens deliberately not sorted (the order is the data's).
VAL = [
    scene(
        "s1", [("zz-a", [OVERLAP, 0.5, 1.0, 3.0, ("nan",), ("now", 2.0)]), ("mm-b", [1.1, 10.0])]
    ),
    scene("s2", [("aa-c", [])]),
]
# By hand, in that order:
VAL_DISTANCES = [0.0, 0.5, 1.0, 3.0, math.nan, 2.0, 1.1, 10.0]
VAL_FLAGS_1_2 = {  # distance <= 1.2; NaN never relevant
    "zz-a": [True, True, True, False, False, False],
    "mm-b": [True, False],
    "aa-c": [],
}
# Finite distances sorted: 0, 0.5, 1.0, 1.1, 2.0, 3.0, 10.0 (n = 7). The 10th percentile sits
# at rank 0.1 * (7 - 1) = 0.6 between 0 and 0.5: 0.3.
VAL_P10 = 0.3
TRAIN = [scene("t1", [("tr-1", [0.2, 5.0, 7.0])])]


@pytest.fixture
def split(monkeypatch):
    monkeypatch.setattr(
        loader, "load_split", lambda cfg, name, workers=0: {"val": VAL, "train": TRAIN}[name]
    )


def outputs(out: Path) -> tuple[dict, np.ndarray, dict]:
    labels = json.loads((out / "labels.json").read_text(encoding="utf-8"))
    summary = json.loads((out / "summary.json").read_text(encoding="utf-8"))
    return labels, np.load(out / "distances.npy"), summary


def test_labels_distances_and_summary_match_a_recount(cli, split, tmp_path):
    """Before, summary.json did not say the margin was the default rather than chosen or
    given, nor its units, the percentile asked for, or how many agents had no distance."""
    out = tmp_path / "r"
    code, printed, err = cli("relevance", str(MICRO), "--out", str(out))
    assert code == 0, err
    labels, distances, summary = outputs(out)
    # One entry per sample, in scene and frame order; one flag per box, in box order.
    assert list(labels) == ["zz-a", "mm-b", "aa-c"]
    assert labels == VAL_FLAGS_1_2
    assert distances.dtype == np.float64 and distances.shape == (8,)
    np.testing.assert_allclose(distances, VAL_DISTANCES, atol=1e-6)
    # Recount: 4 relevant of 8 agents (the NaN one counts as an agent, not relevant), frames
    # with 3, 1 and 0 relevant.
    assert summary["relevant_per_frame"] == pytest.approx(
        {"frames": 3, "mean": 4 / 3, "max": 3, "share": 4 / 8}
    )
    assert summary["split"] == "val" and summary["units"] == "metres"
    assert summary["margin"] == 1.2 and summary["margin_source"].startswith("default")
    assert summary["agents"] == 8 and summary["agents_without_distance"] == 1
    assert summary["relevant_agents"] == 4
    assert summary["percentile"] == 10.0
    assert summary["percentile_distance"] == pytest.approx(VAL_P10)
    assert summary["p10_distance"] == pytest.approx(VAL_P10)
    assert printed.splitlines()[0] == (
        "3 frames, 8 agents; relevant at d_min = 1.20 m: 1.33 per frame (max 3), 50.0% of "
        "agents; the 10th percentile of distances is 0.30 m"
    )


def test_a_margin_of_zero_is_valid_and_keeps_only_touching_corridors(cli, split, tmp_path):
    """eq. 2's `<=`: at d_min = 0 an agent whose corridor meets the ego's is relevant."""
    out = tmp_path / "r"
    assert cli("relevance", str(MICRO), "--out", str(out), "--margin", "0")[0] == 0
    labels, _, summary = outputs(out)
    assert labels == {"zz-a": [True] + [False] * 5, "mm-b": [False, False], "aa-c": []}
    assert summary["margin"] == 0.0 and summary["margin_source"] == "--margin"
    assert summary["relevant_per_frame"]["share"] == pytest.approx(1 / 8)


@pytest.mark.parametrize(("percentile", "expected"), [(0.0, 0.0), (100.0, 10.0), (50.0, 1.1)])
def test_percentiles_at_the_ends_of_0_to_100_are_valid(cli, split, tmp_path, percentile, expected):
    """Before, --percentile 0 and 100 (the minimum and the maximum) were refused, though they
    are percentiles (numpy's and `choose_margin`'s range is [0, 100])."""
    out = tmp_path / "r"
    code, _, err = cli(
        "relevance", str(MICRO), "--out", str(out), "--percentile", f"{percentile:g}"
    )
    assert code == 0, err
    summary = outputs(out)[2]
    assert summary["percentile"] == percentile
    assert summary["percentile_distance"] == pytest.approx(expected)
    assert summary["margin"] == 1.2  # the labels keep the margin in use


@pytest.mark.parametrize(
    ("option", "value"),
    [
        ("--margin", "-0.5"),
        ("--margin", "nan"),
        ("--margin", "inf"),
        ("--percentile", "-0.5"),
        ("--percentile", "100.5"),
        ("--percentile", "nan"),
    ],
)
def test_bad_margins_and_percentiles_are_one_line_errors(cli, split, tmp_path, option, value):
    out = tmp_path / "r"
    code, printed, err = cli("relevance", str(MICRO), "--out", str(out), option, value)
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and printed == ""
    assert lines[0].startswith(f"error: {option}: {float(value)} is not a")
    assert not out.exists()


def test_the_cdf_is_the_empirical_step_cdf_with_the_margin_and_percentile_marked(
    cli, split, tmp_path, monkeypatch
):
    """Before, the plot marked only the margin in use, not the percentile that proposes it,
    and drew the CDF as straight lines between the sorted distances."""
    figures = []
    save = eval_relevance.atomic_save_figure

    def keep(fig, path, dpi):
        figures.append(fig)
        save(fig, path, dpi)

    monkeypatch.setattr(eval_relevance, "atomic_save_figure", keep)
    out = tmp_path / "r"
    assert cli("relevance", str(MICRO), "--out", str(out), "--margin", "2.5")[0] == 0
    assert (out / "cdf.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    (ax,) = figures[0].axes
    assert "(m)" in ax.get_xlabel() and "fraction of agents" in ax.get_ylabel()
    assert ax.get_ylim() == (0, 1)
    curves = [ln for ln in ax.get_lines() if len(ln.get_xdata()) > 2]
    (curve,) = curves
    # F(d) = #{finite distances <= d} / 7, stepping up at each sorted distance.
    assert curve.get_drawstyle() == "steps-post"
    np.testing.assert_allclose(curve.get_xdata(), [0, 0, 0.5, 1.0, 1.1, 2.0, 3.0, 10.0], atol=1e-6)
    np.testing.assert_allclose(curve.get_ydata(), np.arange(8) / 7)
    marks = sorted(
        float(ln.get_xdata()[0]) for ln in ax.get_lines() if len(set(ln.get_xdata())) == 1
    )
    assert marks == pytest.approx([VAL_P10, 2.5])
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    # 2.5 m holds 5 of the 7 agents with a distance; the 10th percentile 1 of 7 (0 <= 0.3).
    assert any("d_min = 2.50 m (71.4%)" in t for t in legend)
    assert any("10th percentile = 0.30 m (14.3%)" in t for t in legend)


def test_a_rerun_into_the_same_folder_replaces_every_file_and_writes_the_summary_last(
    cli, split, tmp_path, monkeypatch
):
    out = tmp_path / "r"
    assert cli("relevance", str(MICRO), "--out", str(out))[0] == 0
    write = relevance.atomic_write_text
    seen = []

    def check_before_summary(path: Path, text: str) -> None:
        if path.name == "summary.json":
            # The other three files are already this run's when the summary is written.
            labels = json.loads((out / "labels.json").read_text(encoding="utf-8"))
            seen.append((list(labels), np.load(out / "distances.npy").size))
        write(path, text)

    monkeypatch.setattr(relevance, "atomic_write_text", check_before_summary)
    args = ["relevance", str(MICRO), "--out", str(out), "--split", "train", "--margin", "5"]
    assert cli(*args)[0] == 0
    assert seen == [(["tr-1"], 3)]
    labels, distances, summary = outputs(out)
    assert labels == {"tr-1": [True, True, False]}  # 0.2 and 5.0 <= 5, 7.0 is not
    np.testing.assert_allclose(distances, [0.2, 5.0, 7.0], atol=1e-6)
    assert summary["split"] == "train" and summary["margin"] == 5.0
    assert summary["relevant_per_frame"] == pytest.approx(
        {"frames": 1, "mean": 2.0, "max": 2, "share": 2 / 3}
    )
    assert sorted(p.name for p in out.iterdir()) == sorted(relevance.FILES)
