"""Relevance labels, the choice of d_min and its CDF plot."""

from __future__ import annotations

import numpy as np
import pytest

from sparsekit.errors import UserError
from sparsekit.eval.relevance import (
    D_MIN,
    HORIZON_STEPS,
    choose_margin,
    corridor_poses,
    plot_distance_cdf,
    relevance_labels,
    relevant_per_frame,
)


def parked(x, y, steps=HORIZON_STEPS):
    return np.tile([x, y, 4.0, 2.0, 0.0], (steps, 1))


def test_the_horizon_is_eleven_keyframes_from_0_to_5_seconds():
    assert HORIZON_STEPS == 11 and D_MIN == 1.2


def test_an_agent_is_relevant_up_to_the_margin_inclusive():
    ego = parked(0, 0)
    agents = np.stack(
        [parked(0, 3.0), parked(0, 3.25), parked(0, 50), np.full((HORIZON_STEPS, 5), np.nan)]
    )  # gaps 1.0, 1.25, 48
    assert relevance_labels(ego, agents).tolist() == [True, False, False, False]
    assert relevance_labels(ego, agents, margin=1.25).tolist() == [True, True, False, False]


def test_corridor_poses_take_x_y_length_width_yaw_from_box_rows():
    rows = np.array([[1, 2, 3, 4.5, 1.9, 1.6, 0.3, 5, 6]])
    assert corridor_poses(rows).tolist() == [[1, 2, 4.5, 1.9, 0.3]]


def test_the_margin_is_the_10th_percentile_ignoring_nan():
    distances = np.r_[np.arange(1, 101, dtype=float), np.nan]
    assert choose_margin(distances) == pytest.approx(np.percentile(np.arange(1, 101), 10))
    assert choose_margin(distances, percentile=50) == pytest.approx(50.5)
    with pytest.raises(UserError, match="no finite corridor distance"):
        choose_margin([np.nan])


def test_the_cdf_plot_is_written(tmp_path):
    path = plot_distance_cdf(np.random.default_rng(0).exponential(8, 500), tmp_path / "cdf.png")
    assert path.stat().st_size > 5000 and path.read_bytes()[:4] == b"\x89PNG"


def test_relevant_per_frame_counts_mean_and_max():
    labels = [np.array([True, False, True]), np.array([False]), np.array([True] * 4)]
    assert relevant_per_frame(labels) == {"frames": 3, "mean": 2.0, "max": 4, "share": 0.75}
