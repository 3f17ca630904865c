"""Greedy centre-distance matching of predictions to ground truth, as the devkit does, vectorised.

The devkit walks the predictions of a class in descending score order; each takes the nearest
ground truth of its sample and class that is not yet taken, if that is nearer than the
threshold (ties in distance go to the earlier ground-truth box). Walking 1.8 million boxes one
by one in Python is slow, so here the walk runs in rounds over the sparse set of candidate
pairs (same sample, same class, distance below the threshold):

each unresolved prediction proposes its nearest untaken candidate; a proposal is final when
no higher-ranked unresolved prediction still has that ground truth among its candidates,
because then nothing the sequential walk does before this prediction can take it, and
everything nearer is already taken by higher-ranked predictions.

The highest-ranked unresolved prediction of every sample and class always settles, so the
rounds end, and in practice after a handful, and the result equals the sequential walk.
"""

from __future__ import annotations

import numpy as np

# Pairs generated at once; bounds memory to a few hundred MB whatever the file size.
_PAIR_CHUNK = 4_000_000


def planar_norm(diff: np.ndarray) -> np.ndarray:
    """Lengths `(N,)` of 2-vectors `(N, 2)`, rounded exactly as the devkit's `np.linalg.norm`.

    The devkit takes `np.linalg.norm` of each difference, a BLAS dot product that may fuse the
    multiply-adds (it does on x86 with FMA). `sqrt(dx * dx + dy * dy)` then differs in the last
    bit for about one pair in twelve, which decides between two ground-truth boxes at the same
    distance on paper. A stack of (1, 2) @ (2, 1) products runs the same dot routine.
    """
    d = np.ascontiguousarray(diff, dtype=np.float64)
    with np.errstate(over="ignore"):  # a length beyond a float is inf, as the devkit's is
        return np.sqrt(np.matmul(d[:, None, :], d[:, :, None]).reshape(len(d)))


def candidate_pairs(
    pred_key: np.ndarray,
    pred_xy: np.ndarray,
    gt_key: np.ndarray,
    gt_xy: np.ndarray,
    max_dist: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All (prediction, ground truth) pairs with equal key and centre distance < `max_dist`.

    Args:
        pred_key, gt_key: `(P,)`, `(G,)` int group keys (sample and class).
        pred_xy, gt_xy: `(P, 2)`, `(G, 2)` centres.
    Returns:
        `(p, g, d)`: prediction rows, ground-truth rows and distances, sorted by prediction
        row, then distance, then ground-truth row.
    """
    order = np.argsort(gt_key, kind="stable")
    sorted_key = gt_key[order]
    start = np.searchsorted(sorted_key, pred_key, side="left")
    count = np.searchsorted(sorted_key, pred_key, side="right") - start
    ends = np.cumsum(count)
    parts: list[tuple[np.ndarray, ...]] = []
    lo = 0
    while lo < len(pred_key):
        hi = int(np.searchsorted(ends, ends[lo] - count[lo] + _PAIR_CHUNK, side="right"))
        hi = max(hi, lo + 1)
        c = count[lo:hi]
        p = np.repeat(np.arange(lo, hi), c)
        offset = np.arange(len(p)) - np.repeat(np.cumsum(c) - c, c)
        g = order[start[p] + offset]
        d = planar_norm(pred_xy[p] - gt_xy[g])
        near = d < max_dist
        parts.append((p[near], g[near], d[near]))
        lo = hi
    if not parts:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty, np.zeros(0)
    p, g, d = (np.concatenate(x) for x in zip(*parts, strict=True))
    sort = np.lexsort((g, d, p))
    return p[sort], g[sort], d[sort]


def greedy_match(
    pairs: tuple[np.ndarray, np.ndarray, np.ndarray],
    threshold: float,
    n_pred: int,
    n_gt: int,
    allowed: np.ndarray | None = None,
) -> np.ndarray:
    """The ground-truth row each prediction matches at `threshold`, or -1.

    Args:
        pairs: `(p, g, d)` from `candidate_pairs`; prediction rows must be in rank order
            (row 0 is walked first).
        allowed: optional `(P,)` bool; predictions outside it take no part.
    """
    p, g, d = pairs
    keep = d < threshold
    if allowed is not None:
        keep &= allowed[p]
    p, g = p[keep], g[keep]
    match = np.full(n_pred, -1, dtype=np.int64)
    taken = np.zeros(n_gt, dtype=bool)
    settled = np.zeros(n_pred, dtype=bool)
    lowest_rank = np.empty(n_gt, dtype=np.int64)
    while p.size:
        live = ~taken[g] & ~settled[p]
        p, g = p[live], g[live]
        if not p.size:
            break
        first = np.ones(p.size, dtype=bool)
        first[1:] = p[1:] != p[:-1]
        proposer, proposed = p[first], g[first]
        lowest_rank[g] = n_pred
        np.minimum.at(lowest_rank, g, p)
        final = lowest_rank[proposed] == proposer
        match[proposer[final]] = proposed[final]
        settled[proposer[final]] = True
        taken[proposed[final]] = True
    return match
