"""Kept, stored, reactivated, dropped and merged, derived from hand-made index sequences."""

from __future__ import annotations

import numpy as np

from sparsekit.viz.stages import (
    DROPPED,
    KEPT,
    MERGED,
    REACTIVATED,
    STORED,
    categories,
    stage_starts,
)

K, S, R, D, M = KEPT, STORED, REACTIVATED, DROPPED, MERGED


def rows(*sites: list[int]) -> list[np.ndarray]:
    """One row per site: the original positions its block processes."""
    return [np.array([s]) for s in sites]


def test_categories_follow_each_item_over_the_sites():
    active = rows([0, 1, 2, 3, 4, 5], [0, 1, 2, 3], [0, 1], [0, 2, 4])
    expected = np.array(
        [
            [K, K, K, K, K, K],
            [K, K, K, K, S, D],  # 4 comes back at site 3, 5 never
            [K, K, S, D, S, D],  # 2 comes back, 3 never
            [K, D, R, D, R, D],  # 2 and 4 return after being absent
        ]
    )
    np.testing.assert_array_equal(categories(active, 6)[:, 0], expected)


def test_an_item_stays_reactivated_once_it_was_absent():
    active = rows([0, 1], [0], [0, 1], [0, 1])
    np.testing.assert_array_equal(categories(active, 2)[:, 0, 1], [K, S, R, R])


def test_rows_are_categorised_independently():
    active = [np.array([[0, 1], [1, 2]]), np.array([[0, 1, 2], [0, 1, 2]])]
    cats = categories(active, 3)
    np.testing.assert_array_equal(cats[0], [[K, K, S], [S, K, K]])
    np.testing.assert_array_equal(cats[1], [[K, K, R], [R, K, K]])


def test_items_folded_into_representatives_are_merged():
    # Position 4 is past the dense layout of 4: a merge buffer's representative.
    active = rows([0, 1, 4], [0, 1, 2, 3])
    np.testing.assert_array_equal(categories(active, 4)[:, 0], [[K, K, M, M], [K, K, R, R]])


def test_a_stage_starts_where_the_active_set_changes():
    active = rows([0, 1, 2, 3], [3, 2, 1, 0], [0, 1], [1, 0], [0, 1, 2, 3])
    assert stage_starts(active, 4) == [0, 2, 4]
