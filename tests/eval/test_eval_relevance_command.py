import json
import os
from pathlib import Path

import numpy as np

import sparsekit
from sparsekit.eval.relevance import sample_corridor_distance, sample_relevance

MICRO = Path(__file__).resolve().parents[1] / "train" / "micro.toml"


def test_corridor_distance_is_exported_at_the_top_level():
    from sparsekit.eval.corridor import corridor_distance

    assert sparsekit.corridor_distance is corridor_distance


def test_sample_relevance_from_batch_rows():
    # ego drives +x at 10 m/s; agent A waits 1 m beside its path, agent B is 20 m to the side
    t = np.arange(11) * 0.5
    ego = np.stack([10 * t, 0 * t, 0 * t], -1)
    a = np.stack([np.full(11, 30.0), np.full(11, 2.4), np.zeros(11)], -1)
    b = np.stack([np.full(11, 30.0), np.full(11, 20.0), np.zeros(11)], -1)
    boxes = np.zeros((2, 9))
    boxes[:, 3:5] = [4.0, 2.0]
    d = sample_corridor_distance(boxes, np.stack([a, b]), ego)
    # A's box spans y in [1.4, 3.4]; the ego's (width 1.73) spans y up to 0.865
    assert np.allclose(d, [1.4 - 0.865, 19.0 - 0.865])
    assert sample_relevance(boxes, np.stack([a, b]), ego).tolist() == [True, False]


def test_relevance_command_writes_labels_cdf_and_counts(cli, tmp_path):
    os.environ.setdefault("SPARSEKIT_CACHE", str(tmp_path / "cache"))
    code, out, _ = cli("relevance", str(MICRO), "--out", str(tmp_path / "r"))
    assert code == 0 and "per frame" in out
    labels = json.loads((tmp_path / "r" / "labels.json").read_text())
    summary = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert summary["relevant_per_frame"]["frames"] == len(labels) == 3
    flags = [f for v in labels.values() for f in v]
    assert sum(flags) / len(flags) == summary["relevant_per_frame"]["share"]
    assert (tmp_path / "r" / "cdf.png").stat().st_size > 1000


def test_relevance_sweeps_what_a_killed_run_left(cli, tmp_path):
    """Before: the temporary file of a write a kill interrupted stayed beside the outputs."""
    os.environ.setdefault("SPARSEKIT_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "r"
    out.mkdir()
    stale = out / ".cdf.png.k1ll3d00.tmp"
    stale.write_bytes(b"half a picture")
    code, _, err = cli("relevance", str(MICRO), "--out", str(out))
    assert code == 0, err
    assert not stale.exists()
    assert sorted(p.name for p in out.iterdir()) == [
        "cdf.png",
        "distances.npy",
        "labels.json",
        "summary.json",
    ]
