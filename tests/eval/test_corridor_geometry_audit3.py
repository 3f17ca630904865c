"""nuScenes-R geometry, third audit: keyframe sampling, yaw wrap, the reader's futures, mirroring,
and how the RA area and the RM relevance enter the detection metrics.

Every expectation is computed here, independently of sparsekit: footprints are built from a
box's centre, nuScenes size `[w, l, h]` and yaw (the length along the heading) as shapely
polygons in the global frame, a corridor is the convex hull of their union (SToRe3D eq. 1), and
distances are shapely's; AP is recomputed from the devkit's rules (greedy matching by score to
the nearest untaken box of the class under the threshold, 101-point precision, AP = mean of
clip(prec[11:] - 0.1, 0) / 0.9). The earlier audits (`test_corridor_geometry_audit.py`,
`..._audit2.py`) are not repeated.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import shapely
import torch
from eval_builders import box
from shapely.geometry import LineString, Point, Polygon
from shapely.ops import unary_union

from sparsekit.data.agents import EGO_SIZE
from sparsekit.data.batch import flip_sample
from sparsekit.data.nuscenes_reader import _box, _futures
from sparsekit.eval.corridor import corridor_distance, swept_hulls
from sparsekit.eval.detection import load_pair
from sparsekit.eval.nuscenes_r import (
    RelevantArea,
    evaluate_all,
    relevant_area_metrics,
    relevant_motion_metrics,
)
from sparsekit.eval.relevance import (
    D_MIN,
    relevance_labels,
    relevant_within,
    sample_corridor_distance,
    sample_relevance,
)

STEPS = 11  # tau = 0, 0.5, ..., 5 s
T = np.arange(STEPS) * 0.5
THRESHOLDS = (0.5, 1.0, 2.0, 4.0)


# ---------------------------------------------------------------- reference geometry


def footprint(x, y, w, length, yaw):
    """The BEV footprint of a box centred at (x, y) with size [w, l, .] turned by yaw."""
    c, s = math.cos(yaw), math.sin(yaw)
    half = [(length / 2, w / 2), (length / 2, -w / 2), (-length / 2, -w / 2), (-length / 2, w / 2)]
    pts = [(x + c * a - s * b, y + s * a + c * b) for a, b in half]
    if length > 0 and w > 0:
        return Polygon(pts)
    ends = sorted(set(pts))
    return Point(ends[0]) if len(ends) == 1 else LineString([ends[0], ends[-1]])


def corridor(boxes):
    """conv(union of footprints) of `(x, y, w, l, yaw)` tuples; None if there are none."""
    shapes = [footprint(*b) for b in boxes]
    return unary_union(shapes).convex_hull if shapes else None


def rows(x, y, yaw, length=4.0, width=2.0):
    """`(11, 5)` corridor rows `[x, y, length, width, yaw]` from per-step (or constant) values."""
    x, y, yaw = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (x, y, yaw)), T)[:3]
    return np.stack([x, y, np.full(x.shape, length), np.full(x.shape, width), yaw], axis=1)


def row_corridor(r):
    return corridor([(x, y, w, length, yaw) for x, y, length, w, yaw in r if np.isfinite(yaw)])


# ---------------------------------------------------------------- reference AP


def reference_ap(preds, gts, th, ignore=()):
    """Devkit AP of one class: `preds` (score, x, y), `gts` and `ignore` (x, y). Unmatched
    predictions that find an untaken `ignore` box under the threshold leave the curve."""
    taken, taken_ignore, tp = set(), set(), []
    for _, px, py in sorted(preds, key=lambda p: -p[0]):
        free = [(math.hypot(px - gx, py - gy), i) for i, (gx, gy) in enumerate(gts)]
        free = [(d, i) for d, i in free if i not in taken]
        if free and min(free)[0] < th:
            taken.add(min(free)[1])
            tp.append(True)
            continue
        spare = [(math.hypot(px - gx, py - gy), i) for i, (gx, gy) in enumerate(ignore)]
        spare = [(d, i) for d, i in spare if i not in taken_ignore]
        if spare and min(spare)[0] < th:
            taken_ignore.add(min(spare)[1])
            continue
        tp.append(False)
    if not gts or not any(tp):
        return 0.0
    tp = np.array(tp)
    ctp, cfp = np.cumsum(tp), np.cumsum(~tp)
    prec = np.interp(np.linspace(0, 1, 101), ctp / len(gts), ctp / (ctp + cfp), right=0)
    return float(np.mean(np.clip(prec[11:] - 0.1, 0, None)) / 0.9)


def pose(x, y, yaw, z=0.0):
    return {"translation": [x, y, z], "rotation": [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]}


def files(gts, preds, ego=None):
    ego = pose(0.0, 0.0, 0.0) if ego is None else ego
    return (
        {"meta": {}, "ego_poses": {"s0": ego}, "results": {"s0": gts}},
        {"meta": {}, "results": {"s0": preds}},
    )


# ---------------------------------------------------------------- corridor sampling


def test_a_turn_between_keyframes_sweeps_only_the_keyframe_boxes():
    # A 4 x 2 car turning on the spot from yaw 0 (tau = 0) to pi/2 (tau >= 0.5): the union of
    # its keyframe boxes is a plus sign whose hull reaches y = 2. A box turning continuously
    # through the angles between would reach sqrt(5) = 2.236 (its corner at yaw atan(2)).
    # The ego, parked with its lower edge at y = 3.3, is 1.3 from the keyframe hull (not
    # relevant) but 1.064 from the continuous sweep (relevant): the corridor is the paper's
    # "discrete future steps", with no pose interpolated between keyframes.
    spin = rows(0.0, 0.0, np.r_[0.0, np.full(STEPS - 1, math.pi / 2)])
    ego = rows(0.0, 4.3, 0.0)
    keyframes = row_corridor(spin)
    dense = corridor([(0.0, 0.0, 2.0, 4.0, a) for a in np.linspace(0, math.pi / 2, 2001)])
    assert keyframes.distance(row_corridor(ego)) == pytest.approx(1.3, abs=1e-12)
    assert dense.distance(row_corridor(ego)) == pytest.approx(3.3 - math.sqrt(5), abs=1e-6)
    assert corridor_distance(ego, spin[None]) == pytest.approx([1.3], abs=1e-12)
    assert relevance_labels(ego, spin[None]).tolist() == [False]
    assert shapely.equals_exact(
        shapely.normalize(swept_hulls(spin[None])[0]), shapely.normalize(keyframes), 1e-12
    )


def test_yaw_across_plus_minus_pi_is_the_same_heading_not_a_sweep_through_zero():
    # A car driving -x with yaw alternating 3.1 / -3.1 (0.083 rad apart across the wrap),
    # and the same headings written 3.1 / 2 pi - 3.1 or shifted by +-2 pi k: the same hull,
    # a thin 5-m slab, not the fan a naive 3.1 -> -3.1 turn through 0 would sweep.
    x = 10 - T
    wrapped = np.where(np.arange(STEPS) % 2, -3.1, 3.1)
    variants = [wrapped, np.where(wrapped < 0, wrapped + 2 * math.pi, wrapped)]
    variants += [wrapped + 6 * math.pi, wrapped - 4 * math.pi]
    agents = np.stack([rows(x, -6.0, v) for v in variants])
    expected = row_corridor(agents[0])
    fan = corridor([(10 - t, -6.0, 2.0, 4.0, a) for t in T for a in np.linspace(3.1, -3.1, 60)])
    assert expected.area < 20.0 < 35.0 < fan.area  # ~ (5 + 4) m x 2 m vs a 2.24-m radius fan
    for hull in swept_hulls(agents):
        assert hull.symmetric_difference(expected).area < 1e-9
    ego = rows(2 * T, 0.0, 0.0, *EGO_SIZE)
    d = corridor_distance(ego, agents)
    np.testing.assert_allclose(d, expected.distance(row_corridor(ego)), atol=1e-9)


def test_agents_without_any_step_interleaved_with_degenerate_ones_keep_their_rows():
    # The vectorised hulls assign corners to agents by index: empty agents first, between and
    # last, next to point and segment agents, must not shift anyone's corridor.
    empty = np.full((STEPS, 5), np.nan)
    point = rows(6.0, 3.5, 0.0, 0.0, 0.0)
    stick = rows(-3 + T, -4.0, 0.4, 3.0, 0.0)
    car = rows(15 - 2 * T, 2.0 + T, math.pi, 4.5, 1.9)
    once = empty.copy()
    once[10] = [9.0, -2.5, 1.0, 1.0, 0.3]
    agents = np.stack([empty, point, empty, empty, stick, car, empty, once, empty])
    ego = rows(2 * T, 0.1 * T**2, 0.05 * T, *EGO_SIZE)
    e = row_corridor(ego)
    expected = [math.nan if np.isnan(a).all() else row_corridor(a).distance(e) for a in agents]
    np.testing.assert_allclose(corridor_distance(ego, agents), expected, atol=1e-12)
    one_by_one = [corridor_distance(ego, a[None])[0] for a in agents]
    np.testing.assert_allclose(corridor_distance(ego, agents), one_by_one, atol=0)


def test_a_zero_margin_keeps_exactly_the_touching_and_overlapping_agents():
    # The ego parked at the origin spans y in [-1, 1]: a 0-wide stick on y = 1 touches it
    # (distance 0), one a float step above does not, a pedestrian inside overlaps it.
    ego = rows(0.0, 0.0, 0.0)
    touching = rows(1.0, 1.0, 0.0, 3.0, 0.0)
    above = rows(1.0, np.nextafter(1.0, 2.0), 0.0, 3.0, 0.0)
    inside = rows(0.5, 0.2, 0.7, 0.6, 0.6)
    agents = np.stack([touching, above, inside])
    e = row_corridor(ego)
    expected = [row_corridor(a).distance(e) for a in agents]
    assert expected[0] == 0.0 and expected[1] > 0.0 and expected[2] == 0.0
    np.testing.assert_array_equal(corridor_distance(ego, agents), expected)
    assert relevance_labels(ego, agents, margin=0.0).tolist() == [True, False, True]
    assert relevant_within(np.array([0.0, 5e-324, np.nan]), 0.0).tolist() == [True, False, False]


# ---------------------------------------------------------------- the reader's futures

N_FRAMES = 14
EGO_C = np.array([9876.5, -5432.1])  # centre of the ego's U-turn, in the global frame


def ego_global(k):
    """The ego's global (x, y, yaw) at keyframe k: a left U-turn of radius 6 m at 0.7 rad/s
    from heading 3.0, so its ego-frame heading passes pi (and wraps) after 4.5 s."""
    psi = 3.0 + 0.7 * 0.5 * k
    return EGO_C[0] + 6 * math.sin(psi), EGO_C[1] - 6 * math.cos(psi), psi


# Agents: (size [w, l, h], global (x, y, yaw) at keyframe k, or None when not annotated).
AGENTS = {
    # A car crossing the turn, its global yaw running through pi between keyframes 1 and 2.
    "car": (
        [1.9, 4.6, 1.7],
        lambda k: (EGO_C[0] - 14 + 2.4 * k, EGO_C[1] + 9, math.pi - 0.1 + 0.06 * k),
    ),
    # A pedestrian walking towards the turn, not annotated at keyframes 3-5 (occluded).
    "pedestrian": (
        [0.7, 0.8, 1.8],
        lambda k: None if 3 <= k <= 5 else (EGO_C[0] + 3, EGO_C[1] - 12 + 0.6 * k, math.pi / 2),
    ),
    # A truck parked well away, and a cyclist that leaves the scene after keyframe 6.
    "truck": ([2.6, 9.5, 3.4], lambda k: (EGO_C[0] + 25, EGO_C[1] + 14, -2.2)),
    "cyclist": (
        [0.6, 1.8, 1.5],
        lambda k: None if k > 6 else (EGO_C[0] + 4 - 1.5 * k, EGO_C[1] + 8.5, -math.pi + 0.05),
    ),
    # A van parked where the ego comes only 5.5-6.5 s ahead (keyframes 11-13).
    "van": ([2.0, 5.0, 2.2], lambda k: (EGO_C[0] + 9.1, EGO_C[1] - 1.5, math.pi / 2)),
}


def world_from(x, y, yaw, z=0.0):
    c, s = math.cos(yaw), math.sin(yaw)
    m = np.eye(4)
    m[:2, :2] = [[c, -s], [s, c]]
    m[:3, 3] = [x, y, z]
    return m


def read_scene():
    """Per keyframe the reader's annotation rows, and `_futures` over the scene."""
    ego_poses = np.stack([world_from(*ego_global(k), z=0.3) for k in range(N_FRAMES)])
    frames, boxes = [], []
    for k in range(N_FRAMES):
        rows_k = {"instance": [], "global": [], "boxes": []}
        for i, (size, where) in enumerate(AGENTS.values()):
            at = where(k)
            if at is None:
                continue
            x, y, yaw = at
            ann = {
                "token": f"{i}-{k}",
                "translation": [x, y, 1.0],
                "size": size,
                "rotation": [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)],
            }
            row, g = _box(None, ann, ego_poses[k], np.linalg.inv(ego_poses[k]))
            rows_k["instance"].append(i)
            rows_k["global"].append(g)
            rows_k["boxes"].append(row)
        frames.append(rows_k)
        boxes.append(np.array(rows_k["boxes"], dtype=np.float32))
    futures, ego_future = _futures(frames, ego_poses)
    return frames, boxes, futures, ego_future


def reference_sample_distances(f, frames, last=None):
    """Global-frame corridor distances of keyframe f's agents, over keyframes f..f+10 (those
    the scene has, up to `last`): the ego's `EGO_SIZE` box centred on its pose."""
    steps = range(f, min(f + STEPS, N_FRAMES) if last is None else last + 1)
    length, width = EGO_SIZE
    ego = corridor([(*ego_global(k)[:2], width, length, ego_global(k)[2]) for k in steps])
    names = list(AGENTS)
    out = []
    for i in frames[f]["instance"]:
        size, where = AGENTS[names[i]]
        seen = [where(k) for k in steps if where(k) is not None]
        out.append(corridor([(x, y, size[0], size[1], yaw) for x, y, yaw in seen]).distance(ego))
    return np.array(out)


@pytest.mark.parametrize("f", [0, 2, 9])
def test_the_readers_futures_measure_as_the_global_scene(f):
    # Global coordinates near 1e4 m, an ego U-turn whose ego-frame yaw wraps at +-pi, a car
    # whose global yaw crosses pi, an occluded pedestrian (steps absent, not interpolated),
    # a cyclist leaving the scene; at keyframe 9 only 5 of the 11 steps remain (the scene has
    # 14 keyframes) for the ego and agents alike.
    frames, boxes, futures, ego_future = read_scene()
    expected = reference_sample_distances(f, frames)
    assert np.all(np.abs(expected - D_MIN) > 1e-2)
    d = sample_corridor_distance(boxes[f], futures[f], ego_future[f])
    np.testing.assert_allclose(d, expected, atol=2e-5)
    labels = sample_relevance(boxes[f], futures[f], ego_future[f])
    assert labels.tolist() == (expected <= D_MIN).tolist()
    assert np.isfinite(ego_future[f]).all(axis=1).sum() == min(STEPS, N_FRAMES - f)
    if f == 0:  # the ego-frame yaw of the U-turn wraps from +pi to -pi between 4 and 4.5 s
        assert np.abs(np.diff(ego_future[f][:, 2])).max() > math.pi


def test_the_scene_mix_has_relevant_and_non_relevant_agents():
    # Guards the test above against a scene where every label is the same.
    frames, boxes, futures, ego_future = read_scene()
    labels = np.concatenate(
        [sample_relevance(boxes[f], futures[f], ego_future[f]) for f in (0, 2, 9)]
    )
    assert labels.any() and not labels.all()


def test_the_horizon_ends_at_5_s_a_later_approach_does_not_count():
    # The reader's futures stop at tau = 5 s (keyframe f + 10, both ends counted). The ego
    # comes within 0.94 m of the parked van only at keyframes 11-13 (5.5-6.5 s ahead): from
    # keyframe 0 the van is 4.71 m away and not relevant; from keyframe 9 it is relevant.
    frames, boxes, futures, ego_future = read_scene()
    van = list(AGENTS).index("van")
    within = reference_sample_distances(0, frames)
    longer = reference_sample_distances(0, frames, last=N_FRAMES - 1)
    assert within[van] > D_MIN + 3 and longer[van] < D_MIN - 0.2
    assert futures[0].shape[1] == STEPS and np.isfinite(futures[0][van]).all()
    d = sample_corridor_distance(boxes[0], futures[0], ego_future[0])
    assert d[van] == pytest.approx(within[van], abs=2e-5)
    assert not sample_relevance(boxes[0], futures[0], ego_future[0])[van]
    assert sample_relevance(boxes[9], futures[9], ego_future[9])[frames[9]["instance"].index(van)]


def test_a_mirrored_sample_keeps_its_distances_and_labels():
    # The left-right flip augmentation mirrors boxes, futures and the ego's future (y and yaw
    # change sign): a reflection is an isometry, so each corridor distance is unchanged.
    frames, boxes, futures, ego_future = read_scene()
    f = 0
    sample = {
        "images": torch.zeros(1, 3, 2, 4),
        "intrinsics": torch.eye(3)[None],
        "extrinsics": torch.eye(4)[None],
        "ego_pose": torch.eye(4, dtype=torch.float64),
        "boxes": torch.as_tensor(boxes[f]),
        "future": torch.as_tensor(futures[f]),
        "ego_future": torch.as_tensor(ego_future[f]),
    }
    flipped = flip_sample(sample, 4)
    mirrored = [flipped[k].numpy() for k in ("boxes", "future", "ego_future")]
    d = sample_corridor_distance(boxes[f], futures[f], ego_future[f])
    np.testing.assert_allclose(sample_corridor_distance(*mirrored), d, atol=1e-9)
    assert (
        sample_relevance(*mirrored).tolist()
        == sample_relevance(boxes[f], futures[f], ego_future[f]).tolist()
    )
    # And both are the global scene's distances (the reference is not mirrored).
    np.testing.assert_allclose(d, reference_sample_distances(f, frames), atol=2e-5)
    assert flipped["ego_future"][1:, 1].lt(0).any() and ego_future[f][1:, 1].min() >= 0


# ---------------------------------------------------------------- relevant area (RA)

EGO_AT, EGO_YAW = np.array([1.0e4, -3.0e3]), 0.9


def at_offset(dx, dy):
    """Global (x, y) of an ego-frame offset from the ego at EGO_AT turned by EGO_YAW."""
    c, s = math.cos(EGO_YAW), math.sin(EGO_YAW)
    return EGO_AT + [c * dx - s * dy, s * dx + c * dy]


def test_the_relevant_area_is_a_disc_not_a_square():
    # Offsets (14.5, 14.5) at 20.51 m and (0, 20.2) are outside the 20-m disc although the
    # first is inside a 20-m square's half-width; (14, 14) at 19.80 m and (-19.9, 0) are in.
    offsets = [(14.5, 14.5), (14.0, 14.0), (-19.9, 0.0), (0.0, 20.2)]
    inside = [math.hypot(*o) < RelevantArea().radius for o in offsets]
    assert inside == [False, True, True, False]
    gts = [box("s0", *at_offset(*o), relevant=True) for o in offsets]
    preds = [box("s0", *at_offset(*o), score=0.9 - 0.1 * i) for i, o in enumerate(offsets)]
    gt, pred = files(gts, preds, pose(*EGO_AT, EGO_YAW))
    ra = relevant_area_metrics(load_pair(gt, pred))
    assert ra["num_gt"] == sum(inside) and ra["num_pred"] == sum(inside)
    assert ra["label_aps"]["car"] == pytest.approx({str(th): 1.0 for th in THRESHOLDS})


def test_the_relevant_area_measures_in_the_ground_plane_whatever_the_height():
    # A box 19.5 m away in the plane but 9 m above the ego (3D distance 21.4 m) is in the
    # area; one at 20.3 m in the plane and level with the ego is out (as the devkit's ego_dist).
    high, level = (
        box("s0", *at_offset(19.5, 0.0), relevant=True),
        box("s0", *at_offset(0.0, -20.3), relevant=True),
    )
    high["translation"][2] = 9.0
    p_high, p_level = (
        box("s0", *at_offset(19.5, 0.0), score=0.9),
        box("s0", *at_offset(0.0, -20.3), score=0.8),
    )
    p_high["translation"][2] = 9.0
    assert math.hypot(19.5, 9.0) > RelevantArea().radius
    gt, pred = files([high, level], [p_high, p_level], pose(*EGO_AT, EGO_YAW))
    ra = relevant_area_metrics(load_pair(gt, pred))
    assert ra["num_gt"] == 1 and ra["num_pred"] == 1
    assert ra["mean_dist_aps"]["car"] == pytest.approx(1.0)


def test_a_prediction_inside_the_area_of_an_object_just_outside_is_a_false_positive():
    # Ground truth at 5 m and at 20.1 m (out); the latter's detection sits at 19.9 m (in) and
    # scores higher: precision 0.5 at full recall, the reference AP at every threshold.
    gts = [box("s0", *at_offset(5.0, 0.0), relevant=True)]
    gts.append(box("s0", *at_offset(20.1, 0.0), relevant=False))
    preds = [
        box("s0", *at_offset(19.9, 0.0), score=0.9),
        box("s0", *at_offset(5.0, 0.0), score=0.5),
    ]
    gt, pred = files(gts, preds, pose(*EGO_AT, EGO_YAW))
    ra = relevant_area_metrics(load_pair(gt, pred))
    assert ra["num_gt"] == 1 and ra["num_pred"] == 2
    expected = reference_ap([(0.9, 19.9, 0.0), (0.5, 5.0, 0.0)], [(5.0, 0.0)], 2.0)
    assert 0 < expected < 1
    for th in THRESHOLDS:
        assert ra["label_aps"]["car"][str(th)] == pytest.approx(expected, abs=1e-12)


# ---------------------------------------------------------------- relevant motion (RM)


def rm_of(gts, preds):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return relevant_motion_metrics(load_pair(*files(gts, preds)))


def test_rm_leaves_out_only_detections_of_non_relevant_boxes_of_their_own_class():
    # A non-relevant pedestrian at (10, 0). A car detected there is a false positive of the
    # car class (matching is per class), a pedestrian detected there leaves the curve.
    ped = {"size": (0.7, 0.8, 1.8)}
    gts = [
        box("s0", 5, 0, relevant=True),
        box("s0", 10, 0, "pedestrian", relevant=False, **ped),
        box("s0", 0, 8, "pedestrian", relevant=True, **ped),
    ]
    preds = [
        box("s0", 10, 0, score=0.9),
        box("s0", 10, 0, "pedestrian", score=0.8, **ped),
        box("s0", 5, 0, score=0.5),
        box("s0", 0, 8, "pedestrian", score=0.3, **ped),
    ]
    rm = rm_of(gts, preds)
    assert rm["num_gt"] == 2
    for th in THRESHOLDS:
        car = reference_ap([(0.9, 10, 0), (0.5, 5, 0)], [(5, 0)], th)
        walker = reference_ap([(0.8, 10, 0), (0.3, 0, 8)], [(0, 8)], th, ignore=[(10, 0)])
        assert rm["label_aps"]["car"][str(th)] == pytest.approx(car, abs=1e-12)
        assert rm["label_aps"]["pedestrian"][str(th)] == pytest.approx(walker, abs=1e-12)
    assert rm["label_aps"]["car"]["1.0"] < 1 and rm["label_aps"]["pedestrian"][
        "1.0"
    ] == pytest.approx(1)


def test_rm_leaves_a_detection_out_only_at_the_thresholds_where_it_matches():
    # 1.5 m from the non-relevant box: a false positive at 0.5 and 1 m, left out at 2 and 4 m.
    gts = [box("s0", 5, 0, relevant=True), box("s0", 15, 0, relevant=False)]
    preds = [box("s0", 16.5, 0, score=0.9), box("s0", 5, 0, score=0.5)]
    rm = rm_of(gts, preds)
    expected = {
        str(th): reference_ap([(0.9, 16.5, 0), (0.5, 5, 0)], [(5, 0)], th, ignore=[(15, 0)])
        for th in THRESHOLDS
    }
    assert expected["0.5"] == expected["1.0"] < 1 and expected["2.0"] == expected[
        "4.0"
    ] == pytest.approx(1)
    assert rm["label_aps"]["car"] == pytest.approx(expected, abs=1e-12)


def test_rm_matches_relevant_truth_first_even_for_a_detection_nearer_a_non_relevant_box():
    # The relevant car R at (5, 0) and a non-relevant N at (5, 2.1); detection H (0.9) at
    # (5, 1.8) is 0.3 from N but 1.8 from R, detection L (0.5) sits on R. Matched against the
    # RM-filtered truth first (the paper's rule): at 0.5 / 1 m H finds no relevant box and is
    # left out (N), L is the TP; at 2 m H takes R (trans_err 1.8) and L is a false positive
    # (N is 2.1 away); at 4 m L is left out instead. A joint match against all truth would
    # pair H with N and L with R at every threshold (AP 1, trans_err 0).
    gts = [box("s0", 5, 0, relevant=True), box("s0", 5, 2.1, relevant=False)]
    preds = [box("s0", 5, 1.8, score=0.9), box("s0", 5, 0, score=0.5)]
    rm = rm_of(gts, preds)
    for th in THRESHOLDS:
        expected = reference_ap([(0.9, 5, 1.8), (0.5, 5, 0)], [(5, 0)], th, ignore=[(5, 2.1)])
        assert rm["label_aps"]["car"][str(th)] == pytest.approx(expected, abs=1e-12)
    assert rm["label_tp_errors"]["car"]["trans_err"] == pytest.approx(1.8, abs=1e-9)


def test_rm_does_not_leave_out_detections_of_boxes_the_official_filters_drop():
    # A non-relevant box with num_pts == 0 is not evaluated at all, so its detection is a
    # false positive, as in the standard metrics; so is a relevant pedestrian beyond its
    # 40-m class range, which also drops from the positives.
    ped = {"size": (0.7, 0.8, 1.8)}
    gts = [
        box("s0", 5, 0, relevant=True, num_pts=10),
        box("s0", 12, 0, relevant=False, num_pts=0),
        box("s0", 42, 0, "pedestrian", relevant=True, num_pts=5, **ped),
    ]
    preds = [
        box("s0", 12, 0, score=0.9),
        box("s0", 5, 0, score=0.5),
        box("s0", 42, 0, "pedestrian", score=0.9, **ped),
    ]
    rm = rm_of(gts, preds)
    assert rm["num_gt"] == 1
    for th in THRESHOLDS:
        car = reference_ap([(0.9, 12, 0), (0.5, 5, 0)], [(5, 0)], th)
        assert rm["label_aps"]["car"][str(th)] == pytest.approx(car, abs=1e-12)
        assert rm["label_aps"]["pedestrian"][str(th)] == 0.0


def test_rm_positives_are_the_relevant_truth_and_predictions_keep_their_own_positions():
    # Predictions are not filtered by any relevance of their own: an unmatched detection far
    # from the corridor (45 m, inside the car range) stays a false positive; the relevant
    # box's detection 0.7 m off is a TP from 1 m on. Reference AP per threshold.
    gts = [box("s0", 5, 0, relevant=True), box("s0", 30, 5, relevant=False)]
    preds = [box("s0", 45, 0, score=0.95), box("s0", 5.7, 0, score=0.6)]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m = evaluate_all(*files(gts, preds))
    for th in THRESHOLDS:
        expected = reference_ap([(0.95, 45, 0), (0.6, 5.7, 0)], [(5, 0)], th, ignore=[(30, 5)])
        assert m["RM"]["label_aps"]["car"][str(th)] == pytest.approx(expected, abs=1e-12)
    assert m["RM"]["num_pred"] == 2 and m["RM"]["num_gt"] == 1
