"""Kept, stored, reactivated, dropped: what happened to each item, from the sites' index sets.

A strategy never says "this token is stored"; what the pictures need follows from which
original positions each site's block processed. Over successive sites `0 .. S-1` of one kind,
an item at site `s` is

- **kept** if the block at `s` processes it and no earlier site set it aside;
- **reactivated** if the block at `s` processes it but an earlier site set it aside (it was
  missing from that site's stream once its block had run: stored, not merged, since a merge
  buffer puts its merged items back after every block, as ToC3D does);
- **stored** if the block at `s` does not process it but a later block does;
- **dropped** if neither the block at `s` nor any later block processes it;
- **merged** if the block at `s` does not process it but processes representatives (positions
  past the dense layout, as a merge buffer appends them): the item is folded into one.

A **stage** is a run of successive sites with the same active set; the figures draw one
picture per stage, at the stage's first site.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

KEPT, STORED, REACTIVATED, DROPPED, MERGED = 0, 1, 2, 3, 4
CATEGORY_NAMES: tuple[str, ...] = ("kept", "stored", "reactivated", "dropped", "merged")


def presence(active: Sequence[np.ndarray], total: int) -> np.ndarray:
    """Which original items each site processes: `[S, R, total]` booleans.

    Args:
        active: per site, the original positions of the active items `[R, N_s]` (one row per
            camera image or sample). Positions outside `[0, total)` (a merge buffer's
            representatives) stand for no original item and are ignored.
        total: items in the dense layout.
    """
    if not active:
        return np.zeros((0, 0, total), dtype=bool)
    rows = np.asarray(active[0]).shape[0]
    out = np.zeros((len(active), rows, total), dtype=bool)
    for s, index in enumerate(active):
        index = np.asarray(index)
        r, i = np.nonzero((index >= 0) & (index < total))
        out[s, r, index[r, i]] = True
    return out


def categories(
    active: Sequence[np.ndarray], total: int, after: Sequence[np.ndarray] | None = None
) -> np.ndarray:
    """The category of every original item at every site: `[S, R, total]` int8 (`KEPT`, ...).

    Args:
        active: per site, original positions of the active items `[R, N_s]`.
        total: items in the dense layout.
        after: per site, original positions of the stream once its block has run `[R, M_s]`
            (a merge buffer has put its merged items back by then, unless the next block
            works on the same merge); None: unknown, and every item missing from a site's
            active set counts as set aside there.
    """
    present = presence(active, total)
    if present.shape[0] == 0:
        return present.astype(np.int8)
    merging = _merging(active, total)  # [S, R]
    # Set aside: left out once a block has run, and not folded into a representative still
    # in the stream (the merge goes on into the next block, which unmerges it).
    if after is None:
        set_aside = ~present
    else:
        set_aside = ~presence(after, total) & ~_merging(after, total)[..., None]
    # absent_before[s]: left out of the stream after some site < s; present_after[s]:
    # present at some site > s.
    absent_before = np.zeros_like(present)
    absent_before[1:] = np.logical_or.accumulate(set_aside, axis=0)[:-1]
    present_after = np.zeros_like(present)
    present_after[:-1] = np.logical_or.accumulate(present[::-1], axis=0)[::-1][1:]
    active_cat = np.where(absent_before, REACTIVATED, KEPT)
    inactive_cat = np.where(present_after, STORED, DROPPED)
    inactive_cat = np.where(merging[..., None], MERGED, inactive_cat)
    return np.where(present, active_cat, inactive_cat).astype(np.int8)


def _merging(index: Sequence[np.ndarray], total: int) -> np.ndarray:
    """`[S, R]`: whether each site's row holds representatives (positions past `total`)."""
    return np.stack([(np.asarray(i) >= total).any(axis=1) for i in index])


def stage_starts(active: Sequence[np.ndarray], total: int) -> list[int]:
    """The sites where a stage begins: the first site, and every site whose active set differs
    from the previous site's."""
    present = presence(active, total)
    return [s for s in range(present.shape[0]) if s == 0 or (present[s] != present[s - 1]).any()]


__all__ = [
    "CATEGORY_NAMES",
    "DROPPED",
    "KEPT",
    "MERGED",
    "REACTIVATED",
    "STORED",
    "categories",
    "presence",
    "stage_starts",
]
