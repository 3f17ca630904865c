"""Reading and validating nuScenes-format box files (submissions and ground truth) into columns.

Both files are `{"meta": {...}, "results": {sample_token: [box, ...]}}`. A box has
`sample_token`, `translation` (global x, y, z in m), `size` ([w, l, h] in m), `rotation`
(quaternion [w, x, y, z]), `velocity` ([vx, vy] in m/s, NaN allowed as in the nuScenes
database), `detection_name` and `attribute_name` ("" for none). Predictions add
`detection_score`. Either may add `num_pts` (lidar + radar points; boxes with 0 are not
evaluated; -1, the devkit's `DetectionBox` default that it writes into the files it dumps, or a
missing value means "unknown" and keeps the box, as the devkit's `filter_eval_boxes` does),
`ego_translation` (box centre minus ego position, global axes) and `relevant` (the nuScenes-R
planning-relevance flag, a bool).

The ground-truth file may also carry, next to `results`:
- `ego_poses`: `{sample_token: {"translation": [x, y, z], "rotation": [w, x, y, z]}}`, the
  ego pose of each sample in the global frame (for nuScenes, the pose of the sample's
  LIDAR_TOP keyframe, the one the devkit uses). When present, every box's `ego_translation`
  (predictions' too) is computed from it, exactly as the devkit's `add_center_dist` does.
- `bike_racks`: `{sample_token: [{"translation", "size", "rotation"}, ...]}`, the
  `static_object.bicycle_rack` annotations; bicycles and motorcycles whose centre lies inside
  one are not evaluated, as in the devkit. Without it that filter is not applied.

Every mistake raises `UserError` naming the file, the box (`results.TOKEN[i].field`) and what
would be valid. Reading is columnar so that millions of boxes load in seconds: fields are
gathered with list comprehensions and checked with numpy; only when that fails is the file
scanned box by box to name the culprit.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields, replace
from itertools import chain
from pathlib import Path
from typing import Any

import numpy as np

from sparsekit.classes import DETECTION_CLASSES
from sparsekit.errors import UserError, not_utf8
from sparsekit.eval.quaternion import yaw_from_quaternion
from sparsekit.strict_json import finite_number, fits_a_float, parse_json

ATTRIBUTE_NAMES: tuple[str, ...] = (
    "pedestrian.moving",
    "pedestrian.sitting_lying_down",
    "pedestrian.standing",
    "cycle.with_rider",
    "cycle.without_rider",
    "vehicle.moving",
    "vehicle.parked",
    "vehicle.stopped",
)
CLASS_INDEX = {name: i for i, name in enumerate(DETECTION_CLASSES)}
ATTRIBUTE_INDEX = {"": -1, **{name: i for i, name in enumerate(ATTRIBUTE_NAMES)}}

# A file given as an already parsed dict is named like this in errors.
Source = str | Path | Mapping[str, Any]


@dataclass(frozen=True)
class BoxTable:
    """Boxes of one file as columns, rows in file order (sample by sample, box by box).

    `sample` indexes `tokens`; `attribute` is -1 for ""; `num_pts` is -1 when unknown;
    `ego_translation` is NaN when unknown; `relevant` is -1 unknown, 0 or 1; `index` is the
    box's position in its sample's list in the file (used to align external relevance labels).
    """

    tokens: tuple[str, ...]
    sample: np.ndarray  # (N,) int64
    index: np.ndarray  # (N,) int64
    translation: np.ndarray  # (N, 3)
    size: np.ndarray  # (N, 3) as [w, l, h]
    yaw: np.ndarray  # (N,)
    velocity: np.ndarray  # (N, 2)
    label: np.ndarray  # (N,) int64, index into DETECTION_CLASSES
    score: np.ndarray  # (N,), -1 for ground truth
    attribute: np.ndarray  # (N,) int64
    num_pts: np.ndarray  # (N,) int64
    ego_translation: np.ndarray  # (N, 3)
    relevant: np.ndarray  # (N,) int8

    def __len__(self) -> int:
        return len(self.sample)

    def select(self, mask: np.ndarray) -> BoxTable:
        """The rows where `mask` (bool or indices) holds, order kept."""
        cols: dict[str, Any] = {
            f.name: getattr(self, f.name)[mask] for f in fields(self) if f.name != "tokens"
        }
        return replace(self, **cols)

    def with_columns(self, **columns: Any) -> BoxTable:
        """A copy with some columns replaced."""
        return replace(self, **columns)


@dataclass(frozen=True)
class BoxFile:
    """One parsed file: its name for messages, its boxes and the ground-truth extras."""

    name: str
    boxes: BoxTable
    meta: dict
    ego_poses: dict[str, tuple[np.ndarray, np.ndarray]] | None  # token -> (t (3,), q (4,))
    bike_racks: dict[str, np.ndarray] | None  # token -> (K, 10) rows t, size, q


# What a box file holds, for messages about one that holds something else.
_LAYOUT = '{"meta": {...}, "results": {sample_token: [box, ...]}}'


def read_json(source: Source, what: str) -> tuple[str, Mapping[str, Any]]:
    """The parsed object and its name; a missing file or invalid JSON is a `UserError`, and so
    is a key that one object repeats (a JSON reader would silently keep only the last)."""
    if isinstance(source, Mapping):
        return f"<{what}>", source
    path = str(source)
    try:
        with open(path, encoding="utf-8") as f:
            text = f.read()
    except FileNotFoundError:
        raise UserError(f"no such {what} file", file=path) from None
    except IsADirectoryError:
        raise UserError(f"is a directory, expected a {what} JSON file", file=path) from None
    except UnicodeDecodeError as err:
        raise UserError(
            f"not a UTF-8 text file: {not_utf8(err)}; save it as UTF-8", file=path
        ) from None
    except OSError as err:
        raise UserError(f"cannot read the {what} file ({err.strerror})", file=path) from None
    data = parse_json(text, file=path, expected=f"give the {what} file as JSON, {_LAYOUT}")
    if not isinstance(data, dict):
        raise UserError(
            f"expected a JSON object, got {type(data).__name__}; give {_LAYOUT}", file=path
        )
    return path, data


def load_box_file(source: Source, *, predictions: bool) -> BoxFile:
    """Parse and validate a submission (`predictions=True`) or a ground-truth file."""
    what = "prediction" if predictions else "ground-truth"
    name, data = read_json(source, what)
    results = data.get("results")
    if not isinstance(results, Mapping):
        raise UserError(
            "missing or not an object; expected {sample_token: [box, ...]}",
            file=name,
            key="results",
        )
    if not predictions and not results:
        raise UserError(
            "no samples; the ground truth lists every sample of its split, with an empty list "
            "where a sample has no boxes",
            file=name,
            key="results",
        )
    meta = data.get("meta", {})
    if predictions and "meta" not in data:
        raise UserError("missing; the submission format needs a meta object", file=name, key="meta")
    if not isinstance(meta, Mapping):
        raise UserError(
            f'got {type(meta).__name__} {meta!r}; expected an object, e.g. {{"use_camera": true}}',
            file=name,
            key="meta",
        )
    boxes = _read_boxes(name, results, predictions)
    ego_poses = None if predictions else _read_ego_poses(name, data, boxes.tokens)
    racks = None if predictions else _read_bike_racks(name, data, boxes.tokens)
    return BoxFile(name, boxes, dict(meta), ego_poses, racks)


def _read_boxes(name: str, results: Mapping[str, Any], predictions: bool) -> BoxTable:
    tokens = tuple(results.keys())
    lists = list(results.values())
    for token, boxes in zip(tokens, lists, strict=True):
        if not isinstance(boxes, list):
            raise UserError("expected a list of boxes", file=name, key=f"results.{token}")
    flat = [b for boxes in lists for b in boxes]
    counts = np.array([len(b) for b in lists], dtype=np.int64)
    sample = np.repeat(np.arange(len(tokens), dtype=np.int64), counts)
    index = np.arange(len(flat), dtype=np.int64) - np.repeat(np.cumsum(counts) - counts, counts)

    def where(i: int, field: str) -> str:
        return f"results.{tokens[sample[i]]}[{index[i]}].{field}"

    def fail(i: int, field: str, message: str) -> UserError:
        return UserError(message, file=name, key=where(i, field))

    for i, b in enumerate(flat):
        if not isinstance(b, dict):
            raise UserError(
                f"expected a box object, got {type(b).__name__}",
                file=name,
                key=f"results.{tokens[sample[i]]}[{index[i]}]",
            )

    def column(field: str, width: int | None, default: Any = None) -> np.ndarray:
        """`field` of every box as a float array of shape (N,) or (N, width)."""
        shape = (len(flat),) if width is None else (len(flat), width)
        if not flat:
            return np.zeros(shape)
        try:
            if default is None:
                values = [b[field] for b in flat]
            else:
                values = [b.get(field, default) for b in flat]
            # No dtype: strings, None or ragged lists then show as a non-numeric array.
            arr = np.array(values)
            # numpy turns true and false among numbers into 1.0 and 0.0: look at the types.
            items = values if width is None else chain.from_iterable(values)
            if arr.dtype.kind in "iuf" and arr.shape == shape and bool not in set(map(type, items)):
                return arr.astype(float)
        except KeyError:
            i = next(i for i, b in enumerate(flat) if field not in b)
            raise fail(i, field, "missing") from None
        except (TypeError, ValueError):
            pass
        for i, b in enumerate(flat):
            _check_number_list(b.get(field, default), width, lambda m, i=i: fail(i, field, m))
        # Numbers all, some integers beyond 64 bits (an array of objects): as floats.
        return np.array(values, dtype=float).reshape(shape)

    def strings(field: str, table: Mapping[str, int], valid: str) -> np.ndarray:
        try:
            values = [b[field] for b in flat]
        except KeyError:
            i = next(i for i, b in enumerate(flat) if field not in b)
            raise fail(i, field, "missing") from None
        try:
            return np.fromiter(map(table.__getitem__, values), np.int64, count=len(values))
        except (KeyError, TypeError):
            i = next(i for i, v in enumerate(values) if not isinstance(v, str) or v not in table)
            raise fail(i, field, f"unknown value {values[i]!r}; valid: {valid}") from None

    mislabelled = (
        (i, b.get("sample_token"))
        for token, boxes, first in zip(tokens, lists, np.cumsum(counts) - counts, strict=True)
        for i, b in enumerate(boxes, start=int(first))
        if b.get("sample_token") != token
    )
    i, found = next(mislabelled, (-1, None))
    if i >= 0:
        listed = tokens[sample[i]]
        message = (
            "missing"
            if "sample_token" not in flat[i]
            else f"{found!r} does not match the sample it is listed under; give {listed!r}"
        )
        raise fail(i, "sample_token", message)

    translation = column("translation", 3)
    size = column("size", 3)
    rotation = column("rotation", 4)
    velocity = column("velocity", 2)
    with np.errstate(over="ignore", under="ignore"):
        volume = np.prod(size, axis=1)  # the scale IoU's, which must be a float too
    checks = [
        (translation, np.isfinite(translation).all(axis=1), "translation",
         "must be 3 finite numbers"),
        (size, (np.isfinite(size) & (size > 0)).all(axis=1), "size",
         "must be 3 positive finite numbers [w, l, h]"),
        (size, np.isfinite(volume) & (volume > 0), "size",
         "must have a volume w * l * h that a float holds (it overflows or underflows to 0 "
         "and the scale IoU is undefined); give [w, l, h] in metres"),
        (rotation, np.isfinite(rotation).all(axis=1) & rotation.any(axis=1), "rotation",
         "must be a non-zero quaternion [w, x, y, z] of finite numbers"),
        (velocity, ~np.isinf(velocity).any(axis=1), "velocity",
         "must be 2 numbers [vx, vy] (NaN allowed, not infinity)"),
    ]  # fmt: skip
    for values, ok, field, message in checks:
        _require(values, ok, fail, field, message)
    label = strings("detection_name", CLASS_INDEX, ", ".join(DETECTION_CLASSES))
    attribute = strings("attribute_name", ATTRIBUTE_INDEX, '"" or ' + ", ".join(ATTRIBUTE_NAMES))
    if predictions:
        score = column("detection_score", None)
        _require(score, np.isfinite(score), fail, "detection_score", "must be a finite number")
    else:
        score = np.full(len(flat), -1.0)
    num_pts = column("num_pts", None, default=-1)
    integral = np.isfinite(num_pts) & (num_pts == np.round(num_pts)) & (num_pts < 2**62)
    # -1 is "unknown", given or missing alike: the devkit's DetectionBox.deserialize reads a
    # missing value as -1 and serialize writes its default -1 back; filter_eval_boxes drops
    # only num_pts == 0. Other negative values are no count.
    counts = integral & (num_pts >= -1)
    _require(
        num_pts,
        counts,
        fail,
        "num_pts",
        "must be a count of points (an integer >= 0) or -1 for unknown",
    )
    ego = _optional_column(flat, "ego_translation", 3, fail)
    # Relevance is the ground truth's (nuScenes-R labels); a prediction's own key is never
    # read, as the devkit reads no key it does not know.
    flags = [None if predictions else b.get("relevant") for b in flat]
    relevant = np.full(len(flat), -1, dtype=np.int8)
    if flags.count(None) < len(flags):
        for i, v in enumerate(flags):
            if v is not None and not isinstance(v, bool):
                raise fail(i, "relevant", f"expected true or false, got {v!r}")
        relevant[:] = [-1 if v is None else int(v) for v in flags]
    return BoxTable(
        tokens=tokens,
        sample=sample,
        index=index,
        translation=translation.reshape(-1, 3),
        size=size.reshape(-1, 3),
        yaw=yaw_from_quaternion(rotation.reshape(-1, 4)),
        velocity=velocity.reshape(-1, 2),
        label=label,
        score=score.reshape(-1),
        attribute=attribute,
        num_pts=num_pts.reshape(-1).astype(np.int64),
        ego_translation=ego,
        relevant=relevant,
    )


def _require(values: np.ndarray, ok: np.ndarray, fail, field: str, message: str) -> None:
    bad = np.flatnonzero(~ok)
    if bad.size:
        i = int(bad[0])
        raise fail(i, field, f"{message}, got {values[i].tolist()}")


def _check_number_list(value: Any, width: int | None, fail) -> None:
    """Raise `fail(message)` unless `value` is a number (width None) or `width` numbers."""
    if width is None:
        items = [value]
        ok = True
    else:
        ok = isinstance(value, list) and len(value) == width
        items = value if ok else []
    ok = ok and all(isinstance(v, int | float) and not isinstance(v, bool) for v in items)
    ok = ok and all(fits_a_float(v) for v in items)
    if not ok:
        expected = "a number" if width is None else f"a list of {width} numbers"
        raise fail(f"expected {expected}, got {value!r}")


def _optional_column(flat: list[dict], field: str, width: int, fail) -> np.ndarray:
    """A column that all boxes carry or none does; NaN where absent."""
    have = [field in b for b in flat]
    out = np.full((len(flat), width), np.nan)
    if not any(have):
        return out
    if not all(have):
        i = have.index(False)
        raise fail(i, field, "missing here but given for other boxes; give it for all or none")
    for i, b in enumerate(flat):
        _check_number_list(b[field], width, lambda m, i=i: fail(i, field, m))
    out[:] = np.array([b[field] for b in flat], dtype=float)
    bad = np.flatnonzero(~np.isfinite(out).all(axis=1))
    if bad.size:
        raise fail(int(bad[0]), field, f"must be finite, got {out[bad[0]].tolist()}")
    return out


def _read_ego_poses(name: str, data: Mapping[str, Any], tokens: tuple[str, ...]):
    poses = data.get("ego_poses")
    if poses is None:
        return None
    if not isinstance(poses, Mapping):
        raise UserError(
            "expected {sample_token: {translation, rotation}}", file=name, key="ego_poses"
        )
    out = {}
    for token in tokens:
        key = f"ego_poses.{token}"
        pose = poses.get(token)
        if not isinstance(pose, Mapping):
            raise UserError("missing; every sample needs an ego pose", file=name, key=key)
        t = _fixed_vector(pose.get("translation"), 3, name, f"{key}.translation")
        q = _fixed_vector(pose.get("rotation"), 4, name, f"{key}.rotation")
        if not q.any():
            raise UserError(
                "must be a non-zero quaternion [w, x, y, z]", file=name, key=f"{key}.rotation"
            )
        out[token] = (t, q)
    return out


def _read_bike_racks(name: str, data: Mapping[str, Any], tokens: tuple[str, ...]):
    racks = data.get("bike_racks")
    if racks is None:
        return None
    if not isinstance(racks, Mapping):
        raise UserError("expected {sample_token: [box, ...]}", file=name, key="bike_racks")
    out = {}
    for token, boxes in racks.items():
        if token not in tokens:
            raise UserError("not a sample of this file", file=name, key=f"bike_racks.{token}")
        if not isinstance(boxes, list):
            raise UserError("expected a list", file=name, key=f"bike_racks.{token}")
        rows = []
        for i, box in enumerate(boxes):
            key = f"bike_racks.{token}[{i}]"
            if not isinstance(box, Mapping):
                raise UserError("expected a box object", file=name, key=key)
            t = _fixed_vector(box.get("translation"), 3, name, f"{key}.translation")
            s = _fixed_vector(box.get("size"), 3, name, f"{key}.size")
            q = _fixed_vector(box.get("rotation"), 4, name, f"{key}.rotation")
            if (s <= 0).any():
                raise UserError(f"must be positive, got {s.tolist()}", file=name, key=f"{key}.size")
            if not q.any():
                raise UserError(
                    "must be a non-zero quaternion [w, x, y, z]", file=name, key=f"{key}.rotation"
                )
            rows.append(np.concatenate([t, s, q]))
        out[token] = np.array(rows, dtype=float).reshape(-1, 10)
    return out


def _fixed_vector(value: Any, width: int, name: str, key: str) -> np.ndarray:
    ok = (
        isinstance(value, list)
        and len(value) == width
        and all(isinstance(v, int | float) and not isinstance(v, bool) for v in value)
        and all(finite_number(v) for v in value)
    )
    if not ok:
        raise UserError(f"expected {width} finite numbers, got {value!r}", file=name, key=key)
    return np.array(value, dtype=float)


def with_relevance(gt: BoxTable, relevance: Mapping[str, Sequence[bool]], name: str) -> BoxTable:
    """`gt` (unfiltered) with its relevance flags from `{sample_token: [flag per box]}`."""
    counts = np.bincount(gt.sample, minlength=len(gt.tokens))
    flags = []
    for token, count in zip(gt.tokens, counts.tolist(), strict=True):
        listed = relevance.get(token)
        if listed is None or len(listed) != count:
            got = "missing" if listed is None else f"{len(listed)} flags"
            raise UserError(
                f"{got}; give one flag per ground-truth box of {name}, {count} here",
                file="<relevance>",
                key=token,
            )
        flags.append(np.asarray(listed, dtype=bool).astype(np.int8).reshape(-1))
    # Rows are sample by sample in file order, as the flags.
    return gt.with_columns(relevant=np.concatenate(flags) if flags else gt.relevant)
