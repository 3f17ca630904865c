"""Reading a nuScenes dataset (v1.0-mini, v1.0-trainval, or a synthetic export) without the devkit.

Keyframes only. Annotations are global in nuScenes; they come out in the ego frame of the
sample (the LIDAR_TOP keyframe's ego pose, or the first camera's where there is no lidar).
Each camera's extrinsics map that ego frame to the camera at the camera's own capture time,
so the small ego motion between the lidar sweep and each exposure is compensated. Sizes are
read from nuScenes' [w, l, h]; velocities as the devkit's `box_velocity` derives them (centre
difference of the neighbouring annotations, at most 1.5 s apart, 3 s for a centred one, times
taken as it takes them), which is what its evaluation scores against: a synthetic export's
`velocity` field (the world's instantaneous velocity) is checked but not read. A heading and a
velocity come out as the ego-frame ones that `sparsekit.eval.export` writes back as the
annotation's global heading and [vx, vy] (`ground_from_global`), so that the ground truth
written from the boxes is the devkit's `load_gt`'s under a tilted ego pose too.
Futures (for the relevance labels) come from each instance's annotations at the next keyframes;
the steps those cannot give come from a synthetic export's `future` and `ego_future` fields
(`nuscenes_format`) where the records carry them.
"""

from __future__ import annotations

import functools
import math
import warnings
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image, UnidentifiedImageError

from sparsekit.classes import DETECTION_CLASSES
from sparsekit.data.cameras import CAMERA_NAMES
from sparsekit.data.config import MAX_METRES, DataConfig, check_version_name
from sparsekit.data.nuscenes_format import CATEGORY_TO_CLASS, VAL_PREFIX, VISIBILITY_LEVELS
from sparsekit.data.nuscenes_splits import MINI_SCENES, MINI_VAL, VAL_SCENES
from sparsekit.data.poses import invert, quaternion_matrix, transform
from sparsekit.data.scene import ATTRIBUTES, FUTURE_STEPS, SceneRecord
from sparsekit.errors import RecipeKeyError, UserError, not_utf8
from sparsekit.strict_json import parse_json

REQUIRED = (
    "attribute",
    "calibrated_sensor",
    "category",
    "ego_pose",
    "instance",
    "log",
    "sample",
    "sample_annotation",
    "sample_data",
    "scene",
    "sensor",
)
RACK = "static_object.bicycle_rack"  # the devkit leaves bicycles and motorcycles in one out
MAX_VELOCITY_GAP = 1.5  # seconds, as in the devkit's box_velocity
# Below this |cos| of the ego's tilt (its z axis all but level) the ground-plane block of its
# rotation is all but singular: headings and velocities then take its transpose.
MIN_GROUND_COS = 1e-6
MAX_TIMESTAMP = 2**53  # microseconds (about the year 2255)
# The smallest size float32 holds as a normal number: below it a box's size is 0 in the batch.
MIN_METRES = float(np.finfo(np.float32).tiny)


def _is_text(v: Any) -> bool:
    return isinstance(v, str)


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _is_timestamp(v: Any) -> bool:
    # Microseconds since 1970, as nuScenes writes them: up to 2^53, where the float64 seconds
    # the memory's time steps come from are still exact to a few microseconds.
    return _is_number(v) and 0 <= v <= MAX_TIMESTAMP


def _is_vector(v: Any, n: int, finite: bool = True) -> bool:
    ok = isinstance(v, list) and len(v) == n
    ok = ok and all(isinstance(x, int | float) and not isinstance(x, bool) for x in v)
    return ok and (not finite or all(map(math.isfinite, v)))


def _is_quaternion(v: Any) -> bool:
    # A squared norm that underflows (or overflows) is what scipy refuses as a zero quaternion.
    return _is_vector(v, 4) and 0 < math.fsum(float(x) * float(x) for x in v) < math.inf


def _is_metres(v: Any) -> bool:
    return _is_vector(v, 3) and all(abs(x) <= MAX_METRES for x in v)


def _is_velocity(v: Any) -> bool:
    return _is_vector(v, 3, finite=False) and all(math.isnan(x) or abs(x) <= MAX_METRES for x in v)


def _is_future(v: Any) -> bool:
    # The export's poses of an agent (or the ego) now and at the next ten keyframes, in the ego
    # frame of the record's sample: null where the annotations give them.
    return (
        isinstance(v, list)
        and len(v) == FUTURE_STEPS
        and all(p is None or _is_metres(p) for p in v)
    )


# What a field the reader uses must hold: a check and the words for a valid value.
KINDS = {
    "text": (_is_text, "a string"),
    "timestamp": (_is_timestamp, "microseconds since 1970, a number from 0 to 2^53"),
    "count": (lambda v: isinstance(v, int) and not isinstance(v, bool) and v >= 0, "a count >= 0"),
    "metres": (_is_metres, f"3 finite numbers of metres, of magnitude at most {MAX_METRES:,.0f}"),
    "velocity": (
        _is_velocity,
        f"3 numbers [vx, vy, vz] in m/s, finite or NaN (unknown), of magnitude at most "
        f"{MAX_METRES:,.0f}",
    ),
    "flag": (lambda v: isinstance(v, bool), "true or false"),
    "quaternion": (_is_quaternion, "a non-zero quaternion [w, x, y, z] of finite numbers"),
    "texts": (lambda v: isinstance(v, list) and all(map(_is_text, v)), "a list of strings"),
    "visibility": (
        lambda v: _is_text(v) and (v == "" or v in VISIBILITY_LEVELS),
        f"a string: a visibility level's token, {', '.join(map(repr, VISIBILITY_LEVELS))}, or '' "
        "(not annotated)",
    ),
    "future": (
        _is_future,
        f"{FUTURE_STEPS} entries, each null or [x, y, yaw] (3 finite numbers of magnitude at most "
        f"{MAX_METRES:,.0f})",
    ),
}
# The fields each table's records need (every record has a `token` too), and optional ones.
FIELDS: dict[str, dict[str, str]] = {
    "attribute": {"name": "text"},
    "calibrated_sensor": {
        "sensor_token": "text",
        "translation": "metres",
        "rotation": "quaternion",
    },
    "category": {"name": "text"},
    "ego_pose": {"translation": "metres", "rotation": "quaternion"},
    "instance": {"category_token": "text"},
    "log": {},
    "sample": {"timestamp": "timestamp", "next": "text"},
    "sample_annotation": {
        "sample_token": "text",
        "instance_token": "text",
        "translation": "metres",
        "size": "metres",
        "rotation": "quaternion",
        # The devkit's detection evaluation adds the two counts of every box (a KeyError there
        # without them), and drops the boxes whose sum is zero.
        "num_lidar_pts": "count",
        "num_radar_pts": "count",
    },
    "sample_data": {
        "sample_token": "text",
        "calibrated_sensor_token": "text",
        "ego_pose_token": "text",
        "filename": "text",
        "is_key_frame": "flag",
    },
    "scene": {"name": "text", "first_sample_token": "text"},
    "sensor": {"channel": "text"},
}
OPTIONAL: dict[str, dict[str, str]] = {
    "sample": {"ego_future": "future"},
    "sample_annotation": {
        "velocity": "velocity",
        "prev": "text",
        "next": "text",
        "attribute_tokens": "texts",
        "visibility_token": "visibility",
        "future": "future",
    },
    "sample_data": {"width": "count", "height": "count"},
    "scene": {"last_sample_token": "text", "nbr_samples": "count"},
}


def check_records(rows: list[Any], table: str, file: str) -> None:
    """Every record of `table` an object with a string `token` and the fields the reader uses,
    each of the right kind; the first that is not is named by its token (else its position)
    and field."""
    needed = {"token": "text", **FIELDS[table]}
    optional = OPTIONAL.get(table, {})
    for i, row in enumerate(rows):
        if not isinstance(row, dict):
            raise UserError(
                f"got {type(row).__name__}; expected a record object",
                file=file,
                key=f"{table}[{i}]",
            )
        token = row.get("token")
        where = f"{table} {token}" if _is_text(token) else f"{table}[{i}]"
        for field, kind in (*needed.items(), *optional.items()):
            if field not in row:
                if field in optional:
                    continue
                raise UserError("missing", file=file, key=f"{where}.{field}")
            check, valid = KINDS[kind]
            if not check(row[field]):
                raise UserError(
                    f"got {row[field]!r}; expected {valid}", file=file, key=f"{where}.{field}"
                )


def check_table_folder(root: Path, version: str) -> Path:
    """`root/version`, the folder of a dataset version's tables; a UserError if there is none
    (what `sparsekit check` looks at without reading the tables). A version that is not one
    folder name is refused here too, for callers that do not come through a recipe."""
    root = Path(root).expanduser()
    check_version_name(version, file=str(root))
    folder = root / version
    if not folder.is_dir():
        raise UserError(
            "no such nuScenes table folder; "
            + _other_versions(root, version)
            + "set data.nuscenes_root to the folder that holds samples/ and "
            f"{version}/*.json ({version!r}: data.nuscenes_version)" + _relative_root(root),
            file=str(folder),
        )
    return folder


class Tables:
    """The JSON tables of one dataset version, each indexed by token."""

    def __init__(self, root: Path, version: str) -> None:
        self.folder = check_table_folder(root, version)
        self.root = self.folder.parent
        self.rows: dict[str, list[dict[str, Any]]] = {n: self._load(n) for n in REQUIRED}
        self.by_token = {n: self._index(n, "token") for n in REQUIRED}
        self._index("scene", "name")  # split lists name scenes: a name must be one scene

    def _index(self, table: str, field: str) -> dict[str, dict[str, Any]]:
        """The records of `table` by `field`, which no two of them may share."""
        out: dict[str, dict[str, Any]] = {}
        for i, row in enumerate(self.rows[table]):
            value = row[field]
            if value in out:
                first = self.rows[table].index(out[value])
                raise UserError(
                    f"{field} {value!r} is also that of {table}[{first}]; each {table} record "
                    f"needs its own {field}",
                    file=self.path(table),
                    key=f"{table}[{i}].{field}",
                )
            out[value] = row
        return out

    def _load(self, name: str) -> list[dict[str, Any]]:
        path = self.folder / f"{name}.json"
        if not path.exists():
            raise UserError(
                "missing nuScenes table; a dataset version's folder holds a JSON file per "
                f"table, and the reader needs {', '.join(f'{n}.json' for n in REQUIRED)}",
                file=str(path),
                key=name,
            )
        try:
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError as err:
            raise UserError(
                f"unreadable JSON: not UTF-8: {not_utf8(err)}; save it as UTF-8",
                file=str(path),
                key=name,
            ) from None
        except OSError as err:
            raise UserError(f"unreadable JSON: {err}", file=str(path), key=name) from None
        rows = parse_json(text, file=str(path), key=name, invalid="unreadable JSON")
        if not isinstance(rows, list):
            raise UserError("expected a JSON list of records", file=str(path), key=name)
        check_records(rows, name, str(path))
        return rows

    def get(self, table: str, token: str, *, referrer: str) -> dict[str, Any]:
        """The record `token` of `table`; a dangling reference is a UserError."""
        try:
            return self.by_token[table][token]
        except KeyError:
            raise UserError(
                f"refers to {table} {token!r}, which does not exist",
                file=str(self.folder / f"{table}.json"),
                key=referrer,
            ) from None

    def path(self, table: str) -> str:
        return str(self.folder / f"{table}.json")


def _other_versions(root: Path, version: str) -> str:
    """What the root holds instead of `version`: its table folders (those with a scene.json)."""
    try:
        held = sorted(p.name for p in root.iterdir() if (p / "scene.json").is_file())
    except OSError:
        return ""
    if not held:
        return ""
    return (
        f"{root} holds the tables of {', '.join(map(repr, held))}, not of {version!r}: set "
        f"data.nuscenes_version = {held[0]!r} to read them, or "
    )


def _relative_root(root: Path) -> str:
    """Where a relative root that does not exist was looked for."""
    if root.is_absolute() or root.exists():
        return ""
    return (
        f"; a relative data.nuscenes_root is taken from the working directory ({Path.cwd()}), "
        "not from the recipe's folder"
    )


def _pose(record: dict[str, Any]) -> np.ndarray:
    return transform(
        quaternion_matrix(np.array(record["rotation"])), np.array(record["translation"])
    )


def _keyframe_data(t: Tables, cameras: tuple[str, ...]) -> dict[str, dict[str, dict]]:
    """sample token -> channel -> keyframe sample_data (cameras and LIDAR_TOP)."""
    channel_of = {}
    for cs in t.rows["calibrated_sensor"]:
        where = f"calibrated_sensor {cs['token']}.sensor_token"
        sensor = t.get("sensor", cs["sensor_token"], referrer=where)
        channel_of[cs["token"]] = sensor["channel"]
    wanted = set(cameras) | {"LIDAR_TOP"}
    out: dict[str, dict[str, dict]] = {}
    for sd in t.rows["sample_data"]:
        if not sd["is_key_frame"]:
            continue
        where = f"sample_data {sd['token']}"
        token = sd["calibrated_sensor_token"]
        cs = t.get("calibrated_sensor", token, referrer=f"{where}.calibrated_sensor_token")
        t.get("sample", sd["sample_token"], referrer=f"{where}.sample_token")
        channel = channel_of[cs["token"]]
        if channel not in wanted:
            continue
        frames = out.setdefault(sd["sample_token"], {})
        if channel in frames:
            raise UserError(
                f"is a second {channel} keyframe of sample {sd['sample_token']!r} (the first: "
                f"sample_data {frames[channel]['token']!r}); a sample has one keyframe per channel",
                file=t.path("sample_data"),
                key=where,
            )
        frames[channel] = sd
    return out


def _keyframe_channels(t: Tables, sample_token: str) -> list[str]:
    """The channels of a sample's keyframe sample_data (for an error message)."""
    sensors = {cs["token"]: cs["sensor_token"] for cs in t.rows["calibrated_sensor"]}
    return sorted(
        {
            t.by_token["sensor"][sensors[sd["calibrated_sensor_token"]]]["channel"]
            for sd in t.rows["sample_data"]
            if sd["sample_token"] == sample_token and sd["is_key_frame"]
        }
    )


def _check_annotation_links(t: Tables) -> None:
    """Every annotation's sample, neighbours and attributes exist. Its `prev` and `next` are
    annotations of the same instance, earlier and later than it, that link back to it: a chain
    that loops or runs on into another object would give the derived velocity another object's
    centre."""
    for ann in t.rows["sample_annotation"]:
        where = f"sample_annotation {ann['token']}"
        t.get("sample", ann["sample_token"], referrer=f"{where}.sample_token")
        t.get("instance", ann["instance_token"], referrer=f"{where}.instance_token")
        for link in ("prev", "next"):
            if ann.get(link):
                t.get("sample_annotation", ann[link], referrer=f"{where}.{link}")
        for token in ann.get("attribute_tokens", []):
            t.get("attribute", token, referrer=f"{where}.attribute_tokens")
    samples, anns = t.by_token["sample"], t.by_token["sample_annotation"]
    for ann in t.rows["sample_annotation"]:
        where = f"sample_annotation {ann['token']}"
        sample = samples[ann["sample_token"]]
        for link, back, order in (("prev", "next", "before"), ("next", "prev", "after")):
            if not ann.get(link):
                continue
            other = anns[ann[link]]
            when = samples[other["sample_token"]]["timestamp"]
            problem = ""
            if other["instance_token"] != ann["instance_token"]:
                problem = (
                    f"an annotation of instance {other['instance_token']!r}, not of this one's "
                    f"{ann['instance_token']!r}"
                )
            elif not (when < sample["timestamp"] if link == "prev" else when > sample["timestamp"]):
                problem = (
                    f"of sample {other['sample_token']!r} at {when!r}, not {order} this "
                    f"annotation's sample at {sample['timestamp']!r}"
                )
            elif other.get(back, ann["token"]) != ann["token"]:
                problem = f"whose {back} is {other[back]!r}, not this annotation"
            if problem:
                raise UserError(
                    f"{link} is {ann[link]!r}, {problem}; {link} must name an annotation of "
                    f"the same instance {order} this one that links back to it",
                    file=t.path("sample_annotation"),
                    key=f"{where}.{link}",
                )


def ground_from_global(world_from_ego: np.ndarray) -> np.ndarray:
    """`[2, 2]`: a global ground-plane vector (a heading's direction, a velocity's [vx, vy]) to
    the ego-frame [x, y] that `sparsekit.eval.export.to_global` turns back into it
    (`R_ego @ [x, y, 0]` cut to x, y): the inverse of the rotation's upper-left block.

    Under a level ego this is the block's transpose, the rotation's inverse. Under a tilted one
    (nuScenes' poses pitch and roll) the inverse rotation cut to the ground would not come back:
    a 3.6 degree tilt put the written heading 2.4 mrad and the velocity 0.04 m/s off the
    annotation's `quaternion_yaw` and `box_velocity[:2]`, which the devkit evaluates against.
    """
    rotation = np.asarray(world_from_ego, dtype=np.float64)[:3, :3]
    block = rotation[:2, :2]
    # A rotation's block has the determinant rotation[2, 2], the cosine of the ego's tilt.
    if abs(rotation[2, 2]) < MIN_GROUND_COS:
        return block.T
    return np.linalg.inv(block)


def _ground_yaw(ground: np.ndarray, rotation: np.ndarray) -> float:
    """Ego-frame yaw of a global rotation `[3, 3]`: its x axis on the ground, as the devkit's
    `quaternion_yaw` takes it, through `ground_from_global`'s `ground`."""
    heading = ground @ rotation[:2, 0]
    return float(np.arctan2(heading[1], heading[0]))


def _box(
    t: Tables, ann: dict[str, Any], world_from_ego: np.ndarray, ego_from_world: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Ego-frame box row (velocity filled later) and the annotation's global pose `[4, 4]`: the
    centre by the whole 3D transform, the yaw through `ground_from_global`."""
    key = f"sample_annotation {ann['token']}"
    size = np.asarray(ann["size"], dtype=np.float64)
    centre = np.asarray(ann["translation"], dtype=np.float64)
    if np.any(size < MIN_METRES):
        raise UserError(
            f"size {ann['size']} has an entry below {MIN_METRES:.3g} m (non-positive, or 0 in "
            "the batch's float32 boxes); sizes are [w, l, h] > 0",
            file=t.path("sample_annotation"),
            key=key,
        )
    rot = quaternion_matrix(np.array(ann["rotation"], dtype=np.float64))
    p = ego_from_world @ np.append(centre, 1.0)
    yaw = _ground_yaw(ground_from_global(world_from_ego), rot)
    w, l, h = size
    world_from_box = np.eye(4)
    world_from_box[:3, :3], world_from_box[:3, 3] = rot, centre
    return np.array([p[0], p[1], p[2], l, w, h, yaw, np.nan, np.nan]), world_from_box


def _velocity(t: Tables, ann: dict[str, Any]) -> np.ndarray:
    """Global velocity [vx, vy, vz] of an annotation (NaN when it cannot be derived), by
    `box_velocity`; the neighbours' samples are looked up in the whole table, as an instance's
    chain may leave its scene."""
    prev = t.by_token["sample_annotation"].get(ann.get("prev", ""))
    nxt = t.by_token["sample_annotation"].get(ann.get("next", ""))
    first, last = prev or ann, nxt or ann
    if first is last:
        return np.full(3, np.nan)
    samples = t.by_token["sample"]
    return box_velocity(
        np.asarray(first["translation"]),
        np.asarray(last["translation"]),
        samples[first["sample_token"]]["timestamp"],
        samples[last["sample_token"]]["timestamp"],
        centred=bool(prev and nxt),
    )


def box_velocity(
    first: np.ndarray, last: np.ndarray, first_us: int, last_us: int, *, centred: bool
) -> np.ndarray:
    """The devkit's `box_velocity` of an annotation from the global centres `[3]` of its chain's
    first and last annotation of the three (previous, itself, next) and their samples'
    timestamps (microseconds): NaN when they are more than 1.5 s apart (3 s for a centred
    one, both neighbours there) or not apart at all. Times are `1e-6 * timestamp` and the gap
    their difference, as the devkit takes them: its rounding decides a gap of exactly 1.5 s.
    """
    dt = 1e-6 * last_us - 1e-6 * first_us
    limit = 2 * MAX_VELOCITY_GAP if centred else MAX_VELOCITY_GAP
    return (last - first) / dt if 0 < dt <= limit else np.full(3, np.nan)


def _intrinsic(t: Tables, cs: dict[str, Any]) -> np.ndarray:
    """A camera's 3x3 intrinsic matrix: finite, [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with
    focal lengths > 0, invertible."""
    k = cs.get("camera_intrinsic")
    if not (isinstance(k, list) and len(k) == 3 and all(_is_vector(r, 3) for r in k)):
        raise UserError(
            f"camera_intrinsic {k!r} is not a 3x3 matrix of finite numbers",
            file=t.path("calibrated_sensor"),
            key=f"calibrated_sensor {cs['token']}",
        )
    m = np.asarray(k, dtype=np.float64)
    # The last row is what divides by depth: [0, 0, 2] would halve every projection.
    form = m[1, 0] == 0 and bool((m[2] == (0.0, 0.0, 1.0)).all())
    if not (form and m[0, 0] > 0 and m[1, 1] > 0 and np.linalg.cond(m) < 1e12):
        raise UserError(
            f"camera_intrinsic {k!r} is not a camera matrix; expected [[fx, s, cx], "
            "[0, fy, cy], [0, 0, 1]] with focal lengths fx, fy > 0 (invertible)",
            file=t.path("calibrated_sensor"),
            key=f"calibrated_sensor {cs['token']}",
        )
    return m


def _check_image(image: Path, sd: dict[str, Any], *, key: str) -> None:
    """A camera image's header (decoding waits for the loader): an image PIL knows, in colour
    without alpha, of the size its sample_data declares (where it declares one), which is the
    size the camera's intrinsics are for."""
    where = f"sample_data {sd['token']}"
    if image.stat().st_size == 0:
        raise UserError(
            f"is empty (0 bytes); {where}.filename names it: give the path of its JPEG",
            file=str(image),
            key=key,
        )
    try:
        with Image.open(image) as im:
            size, mode, bands, info = im.size, im.mode, im.getbands(), im.info
    except (UnidentifiedImageError, OSError, Image.DecompressionBombError) as err:
        why = "not an image format PIL knows" if isinstance(err, UnidentifiedImageError) else err
        raise UserError(
            f"unreadable image ({why}); {where}.filename names it: give the path of its JPEG",
            file=str(image),
            key=key,
        ) from None
    what = ""
    if "A" in bands or "a" in bands or "transparency" in info:
        what = f"has an alpha channel (mode {mode})"
    elif len(bands) == 1 and mode != "P":
        what = f"is a one-channel grayscale image (mode {mode})"
    if what:
        raise UserError(
            f"{what}; camera images are colour without alpha, as nuScenes' RGB JPEGs: save it "
            "as an RGB JPEG",
            file=str(image),
            key=key,
        )
    declared = (sd.get("width", 0), sd.get("height", 0))
    if all(declared) and size != declared:
        raise UserError(
            f"is {size[0]}x{size[1]} pixels, yet {where} declares {declared[0]}x{declared[1]} "
            "(width x height), the size its camera_intrinsic is for; give the image at that "
            "size, or set width, height and camera_intrinsic for this one",
            file=str(image),
            key=key,
        )


def _category(t: Tables, instance_token: str, referrer: str) -> str:
    """The nuScenes category name of an instance (refused unless it is a v1.0 one)."""
    inst = t.get("instance", instance_token, referrer=referrer)
    referrer = f"instance {instance_token}.category_token"
    cat = t.get("category", inst["category_token"], referrer=referrer)
    if cat["name"] not in CATEGORY_TO_CLASS:
        raise UserError(
            f"unknown category {cat['name']!r}; expected a nuScenes v1.0 category "
            f"such as 'vehicle.car'",
            file=t.path("category"),
            key=f"category {cat['token']}",
        )
    return cat["name"]


def _rack(t: Tables, ann: dict[str, Any]) -> dict[str, list[float]]:
    """A `static_object.bicycle_rack` annotation as the ground-truth file's `bike_racks` entry
    (global translation, size [w, l, h], rotation [w, x, y, z], as the table holds them; their
    shapes, finiteness and a non-zero quaternion are `check_records`'s)."""
    if min(ann["size"]) <= 0:  # the box file refuses it
        raise UserError(
            f"got size {ann['size']}; a bicycle rack needs a positive size [w, l, h]",
            file=t.path("sample_annotation"),
            key=f"sample_annotation {ann['token']}",
        )
    return {k: [float(v) for v in ann[k]] for k in ("translation", "size", "rotation")}


def scene_samples(t: Tables, scene: dict[str, Any]) -> list[dict[str, Any]]:
    """A scene's samples along their `next` links from its first, checked to be a chain of
    this scene (at least one sample, `prev` and `scene_token` agreeing where the records have
    them) in increasing time."""
    if not scene["first_sample_token"]:
        raise UserError(
            "got ''; a scene needs at least one sample (its first sample's token)",
            file=t.path("scene"),
            key=f"scene {scene['token']}.first_sample_token",
        )
    samples: list[dict[str, Any]] = []
    token, seen = scene["first_sample_token"], set()
    while token:
        if token in seen:
            raise UserError(
                f"the samples' next links of scene {scene['name']!r} loop back to {token!r}; "
                "each scene's samples must form a chain",
                file=t.path("sample"),
                key=f"sample {samples[-1]['token']}.next",
            )
        seen.add(token)
        before = samples[-1] if samples else None
        referrer = (
            f"sample {before['token']}.next"
            if before
            else f"scene {scene['token']}.first_sample_token"
        )
        sample = t.get("sample", token, referrer=referrer)
        key = f"sample {token}"
        prev = before["token"] if before else ""
        if sample.get("prev", prev) != prev:
            via = f"the next of sample {prev!r}" if before else "its scene's first"
            raise UserError(
                f"prev is {sample['prev']!r}, yet this sample is {via}; prev must name the "
                f"sample before it ({prev!r})",
                file=t.path("sample"),
                key=f"{key}.prev",
            )
        if sample.get("scene_token", scene["token"]) != scene["token"]:
            raise UserError(
                f"scene_token is {sample['scene_token']!r}, yet the sample is in the chain of "
                f"scene {scene['token']!r} ({scene['name']!r})",
                file=t.path("sample"),
                key=f"{key}.scene_token",
            )
        if before is not None and not sample["timestamp"] > before["timestamp"]:
            raise UserError(
                f"got {sample['timestamp']!r}, not after the previous sample's "
                f"{before['timestamp']!r}; a scene's samples must be in increasing time",
                file=t.path("sample"),
                key=f"{key}.timestamp",
            )
        samples.append(sample)
        token = sample["next"]
    return samples


def scene_chains(t: Tables) -> dict[str, list[dict[str, Any]]]:
    """Every scene's samples (`scene_samples`) by scene token, checked together: no sample in
    the chains of two scenes, nor one that names a scene of the table left out of that scene's
    chain (a chain that skips it)."""
    chains = {scene["token"]: scene_samples(t, scene) for scene in t.rows["scene"]}
    chained: dict[str, str] = {}
    for scene in t.rows["scene"]:
        for sample in chains[scene["token"]]:
            other = chained.setdefault(sample["token"], scene["name"])
            if other != scene["name"]:
                raise UserError(
                    f"is in the chains of next links of scenes {other!r} and {scene['name']!r}; "
                    "a sample belongs to one scene",
                    file=t.path("sample"),
                    key=f"sample {sample['token']}",
                )
    for sample in t.rows["sample"]:
        named = t.by_token["scene"].get(sample.get("scene_token", ""))
        if named is not None and sample["token"] not in chained:
            raise UserError(
                f"names scene {named['name']!r}, whose chain of next links (from its "
                "first_sample_token) never reaches this sample",
                file=t.path("sample"),
                key=f"sample {sample['token']}.scene_token",
            )
    for scene in t.rows["scene"]:
        _check_chain_end(t, scene, chains[scene["token"]])
    return chains


def _check_chain_end(t: Tables, scene: dict[str, Any], samples: list[dict[str, Any]]) -> None:
    """A scene's last_sample_token and nbr_samples, where it has them, agree with its chain:
    without scene_token, a next of '' cutting the chain short shows only there."""
    key, last = f"scene {scene['token']}", samples[-1]["token"]
    if scene.get("last_sample_token", last) != last:
        raise UserError(
            f"is {scene['last_sample_token']!r}, yet the next links from its first sample end "
            f"at sample {last!r} ({len(samples)} in the chain); a chain cut short (a next of '') "
            "would lose the scene's later samples",
            file=t.path("scene"),
            key=f"{key}.last_sample_token",
        )
    if scene.get("nbr_samples", len(samples)) != len(samples):
        raise UserError(
            f"is {scene['nbr_samples']!r}, yet the next links from its first sample reach "
            f"{len(samples)} samples; a scene counts the samples of its chain",
            file=t.path("scene"),
            key=f"{key}.nbr_samples",
        )


def read_scene(
    t: Tables,
    scene: dict[str, Any],
    samples: list[dict[str, Any]],
    keyframes: dict,
    cameras: tuple[str, ...],
    instance_ids: dict[str, int],
    anns_of: dict[str, list[dict]],
) -> SceneRecord:
    """One scene's keyframes (its `samples`, in order) as a SceneRecord."""
    attr_name = {a["token"]: a["name"] for a in t.rows["attribute"]}
    poses, intrinsics, extrinsics, paths = [], [], [], []
    frames: list[dict[str, list]] = []
    bike_racks: list[list[dict[str, list[float]]]] = []
    for s in samples:
        data = keyframes.get(s["token"], {})
        missing = [c for c in cameras if c not in data]
        if missing:
            held = _keyframe_channels(t, s["token"])
            raise UserError(
                f"no keyframe image for {', '.join(missing)} (its keyframe sample_data are of "
                f"{', '.join(held) if held else 'no channel'}); every sample needs a keyframe "
                f"(is_key_frame true) of each camera {', '.join(cameras)}, the channel of its "
                "calibrated_sensor's sensor",
                file=t.path("sample_data"),
                key=f"sample {s['token']}",
            )
        ref = data.get("LIDAR_TOP", data[cameras[0]])
        referrer = f"sample_data {ref['token']}.ego_pose_token"
        ego = _pose(t.get("ego_pose", ref["ego_pose_token"], referrer=referrer))
        ego_inv, ground = invert(ego), ground_from_global(ego)
        ks, es, ps = [], [], []
        for cam in cameras:
            sd = data[cam]
            where = f"sample_data {sd['token']}"
            token = sd["calibrated_sensor_token"]
            cs = t.get("calibrated_sensor", token, referrer=f"{where}.calibrated_sensor_token")
            cam_ego = _pose(
                t.get("ego_pose", sd["ego_pose_token"], referrer=f"{where}.ego_pose_token")
            )
            # camera <- camera-time ego <- global <- sample-time ego
            es.append(invert(_pose(cs)) @ invert(cam_ego) @ ego)
            ks.append(_intrinsic(t, cs))
            image = t.root / sd["filename"]
            if not image.is_file():  # a filename "" names the dataset's own folder
                what = "is a folder, not an image" if image.is_dir() else "missing image"
                raise UserError(
                    f"{what}; {where}.filename {sd['filename']!r} names it (relative to "
                    "data.nuscenes_root); give the path of its JPEG",
                    file=str(image),
                    key=f"sample {s['token']}",
                )
            _check_image(image, sd, key=f"sample {s['token']}")
            ps.append(str(image))
        poses.append(ego)
        intrinsics.append(np.stack(ks))
        extrinsics.append(np.stack(es))
        paths.append(ps)
        rows: dict[str, list] = {
            k: []
            for k in (
                "boxes",
                "labels",
                "attributes",
                "num_pts",
                "visibility",
                "instance",
                "tokens",
                "global",
                "future",
            )
        }
        racks: list[dict[str, list[float]]] = []
        for ann in anns_of.get(s["token"], []):
            key = f"sample_annotation {ann['token']}"
            category = _category(t, ann["instance_token"], f"{key}.instance_token")
            if category == RACK:
                racks.append(_rack(t, ann))
            if CATEGORY_TO_CLASS[category] is None:
                continue
            label = DETECTION_CLASSES.index(CATEGORY_TO_CLASS[category])
            box, world_from_box = _box(t, ann, ego, ego_inv)
            box[7:9] = ground @ _velocity(t, ann)[:2]
            tokens = ann.get("attribute_tokens", [])
            if len(tokens) > 1:
                # As the devkit's load_gt: only for the boxes it evaluates (those of the split,
                # of a detection class); other annotations may carry several.
                raise UserError(
                    f"got {len(tokens)} attribute tokens {tokens!r}; a nuScenes annotation of a "
                    "detection class has at most one (the devkit's detection evaluation refuses "
                    "more)",
                    file=t.path("sample_annotation"),
                    key=f"{key}.attribute_tokens",
                )
            attrs = [attr_name[a] for a in tokens]
            unknown = next((a for a in attrs if a not in ATTRIBUTES[1:]), None)
            if unknown is not None:
                token = ann["attribute_tokens"][attrs.index(unknown)]
                raise UserError(
                    f"unknown attribute {unknown!r} (of {key}); expected a nuScenes v1.0 "
                    f"attribute: {', '.join(ATTRIBUTES[1:])}",
                    file=t.path("attribute"),
                    key=f"attribute {token}",
                )
            rows["boxes"].append(box)
            rows["labels"].append(label)
            rows["attributes"].append(next((a for a in attrs if a in ATTRIBUTES), ""))
            rows["num_pts"].append(int(ann["num_lidar_pts"]) + int(ann["num_radar_pts"]))
            vis = str(ann.get("visibility_token", ""))
            rows["visibility"].append(int(vis) if vis.isdigit() else 0)
            rows["instance"].append(instance_ids[ann["instance_token"]])
            rows["tokens"].append((ann["instance_token"], ann["token"]))
            rows["global"].append(world_from_box)
            rows["future"].append(ann.get("future"))
        frames.append(rows)
        bike_racks.append(racks)
    ego_poses = np.stack(poses)
    futures, ego_future = _futures(frames, ego_poses, [s.get("ego_future") for s in samples])
    return SceneRecord(
        name=scene["name"],
        token=scene["token"],
        sample_tokens=[s["token"] for s in samples],
        timestamps=np.array([s["timestamp"] / 1e6 for s in samples]),
        ego_pose=ego_poses,
        intrinsics=np.stack(intrinsics),
        extrinsics=np.stack(extrinsics),
        camera_names=cameras,
        image_paths=paths,
        boxes=[np.array(r["boxes"], dtype=np.float32).reshape(-1, 9) for r in frames],
        labels=[np.array(r["labels"], dtype=np.int64) for r in frames],
        attributes=[r["attributes"] for r in frames],
        num_pts=[np.array(r["num_pts"], dtype=np.int64) for r in frames],
        visibility=[np.array(r["visibility"], dtype=np.int64) for r in frames],
        instance=[np.array(r["instance"], dtype=np.int64) for r in frames],
        future=futures,
        ego_future=ego_future,
        instance_tokens=[[a for a, _ in r["tokens"]] for r in frames],
        annotation_tokens=[[b for _, b in r["tokens"]] for r in frames],
        bike_racks=bike_racks,
    )


def _to_frame(pose: np.ndarray, ego_from_world: np.ndarray, ground: np.ndarray) -> np.ndarray:
    """A global pose `[4, 4]` (a box's or the ego's) as [x, y, yaw] in an ego frame as `_box`
    makes the box rows (the centre by the whole 3D transform, the yaw through the frame's
    `ground_from_global`), so that a tilted ego pose puts each future at tau = 0 on its box."""
    local = ego_from_world @ pose
    return np.array([local[0, 3], local[1, 3], _ground_yaw(ground, pose[:3, :3])])


def _fill(out: np.ndarray, poses: list[list[float] | None] | None) -> None:
    """Steps `[T, 3]` of a future the keyframes left NaN, from an export's `future` (or
    `ego_future`) field, where it has them."""
    for k, pose in enumerate(poses or []):
        if pose is not None and np.isnan(out[k]).any():
            out[k] = pose


def _futures(
    frames: list[dict[str, list]],
    ego_poses: np.ndarray,
    ego_rides: list[list[list[float] | None] | None] | None = None,
) -> tuple[list[np.ndarray], np.ndarray]:
    """Agent futures from the instances' annotations at the next keyframes, and the ego's;
    steps they do not give (after the scene's last keyframe, or where an agent is not
    annotated) from the export's `future` and `ego_future` fields where a record has them."""
    n = len(frames)
    where = [{inst: g for inst, g in zip(r["instance"], r["global"], strict=True)} for r in frames]
    futures, ego_future = [], np.full((n, FUTURE_STEPS, 3), np.nan)
    for f, rows in enumerate(frames):
        ego_from_world, ground = invert(ego_poses[f]), ground_from_global(ego_poses[f])
        fut = np.full((len(rows["instance"]), FUTURE_STEPS, 3), np.nan)
        for k in range(FUTURE_STEPS):
            if f + k >= n:
                break
            ego_future[f, k] = _to_frame(ego_poses[f + k], ego_from_world, ground)
            for m, inst in enumerate(rows["instance"]):
                g = where[f + k].get(inst)
                if g is not None:
                    fut[m, k] = _to_frame(g, ego_from_world, ground)
        for m, poses in enumerate(rows.get("future", [])):
            _fill(fut[m], poses)
        _fill(ego_future[f], ego_rides[f] if ego_rides else None)
        futures.append(fut.astype(np.float32))
    return futures, ego_future.astype(np.float32)


def read_nuscenes(
    root: str | Path,
    version: str,
    scene_names: list[str] | None = None,
    cameras: tuple[str, ...] = CAMERA_NAMES,
    tables: Tables | None = None,
) -> list[SceneRecord]:
    """The keyframes of a nuScenes dataset's scenes (all, or those named), in table order.

    Args:
        root: folder holding `samples/` and the version folder.
        version: table folder name, e.g. "v1.0-mini".
        scene_names: scenes to read (None: all).
        cameras: channels to read, in view order.
        tables: the dataset's tables if already loaded.
    """
    t = tables if tables is not None else Tables(Path(root), version)
    keyframes = _keyframe_data(t, cameras)
    chains = scene_chains(t)
    _check_annotation_links(t)  # after the chains: it compares the samples' times
    instance_ids = {r["token"]: i for i, r in enumerate(t.rows["instance"])}
    anns_of: dict[str, list[dict]] = {}
    for ann in t.rows["sample_annotation"]:
        anns_of.setdefault(ann["sample_token"], []).append(ann)
    scenes = t.rows["scene"]
    if scene_names is not None:
        known = {s["name"] for s in scenes}
        unknown = [n for n in scene_names if n not in known]
        if unknown:
            raise UserError(
                f"no scene named {unknown[0]!r} ({len(known)} scenes, e.g. {sorted(known)[:3]})",
                file=t.path("scene"),
                key="scene",
            )
        scenes = [s for s in scenes if s["name"] in set(scene_names)]
    return [
        read_scene(t, s, chains[s["token"]], keyframes, cameras, instance_ids, anns_of)
        for s in scenes
    ]


def official_val_scenes(names: list[str]) -> list[str]:
    """nuScenes' official validation scenes among `names`, in the split's order: on v1.0-mini
    the devkit's `mini_val` (two of its ten scenes; two others of them are in `val`), else its
    `val` (`nuscenes_splits.VAL_SCENES`)."""
    present = set(names)
    if present == MINI_SCENES:
        return list(MINI_VAL)
    return [n for n in VAL_SCENES if n in present]


@functools.cache
def _warn_fallback_split(root: str, val: int, scenes: int) -> None:
    """Say once per process (not for the train split and again for the val split) that a
    dataset's validation scenes are a guess."""
    warnings.warn(
        f"{root}: data.val_split is empty: validating on the last {val} of {scenes} scenes by "
        "name: none of them is in nuScenes' official val split; set data.val_split to the "
        "scenes to validate on",
        UserWarning,
        stacklevel=3,
    )


def _listed_scenes(setting: str) -> list[str]:
    """The scene names of a split setting (`data.train_split`, `data.val_split`): comma-separated,
    each stripped of surrounding blanks; a setting of blanks and commas lists none."""
    return [n.strip() for n in setting.split(",") if n.strip()]


def split_scene_names(names: list[str], cfg: DataConfig, split: str) -> list[str]:
    """Scene names of a split: the configured lists, the synthetic export's own split,
    nuScenes' official val scenes among them (v1.0-mini's mini_val on the mini), or else the
    last 20% (by name, with a warning) for validation; training takes the rest."""
    configured = _listed_scenes(cfg.val_split)
    listed = _listed_scenes(cfg.train_split) if split == "train" else configured
    if listed:
        return listed
    val = [n for n in names if n.startswith(VAL_PREFIX)]
    if not val and not configured:
        val = official_val_scenes(names)
    if not val and not configured:
        ordered = sorted(names)
        val = ordered[len(ordered) - max(1, len(ordered) // 5) :]
        _warn_fallback_split(str(cfg.nuscenes_root), len(val), len(ordered))
    other = configured or val
    return val if split == "val" else [n for n in names if n not in set(other)]


def nuscenes_split(cfg: DataConfig, split: str) -> list[SceneRecord]:
    """The `split` ("train" or "val") of the nuScenes dataset that `cfg` names."""
    t = Tables(Path(cfg.nuscenes_root), cfg.nuscenes_version)
    every = [s["name"] for s in t.rows["scene"]]
    if not every:
        raise UserError(
            "holds no scene; a nuScenes dataset needs at least one", file=t.path("scene")
        )
    table, known = t.path("scene"), set(every)
    other = "val" if split == "train" else "train"
    for side in (split, other):
        # Both lists: a misspelt name in the other one would silently move its scene here.
        setting = f"data.{side}_split"
        listed = _listed_scenes(getattr(cfg, f"{side}_split"))
        unknown = [n for n in listed if n not in known]
        if unknown:
            raise RecipeKeyError(
                f"{unknown[0]!r} is not a scene of {table} ({len(every)} scenes, e.g. "
                f"{sorted(every)[:3]}); list names from its 'name' column, comma-separated",
                key=setting,
            )
    setting = f"data.{split}_split"
    names = split_scene_names(every, cfg, split)
    if not names:
        raise RecipeKeyError(
            f"the {split} split holds none of the {len(every)} scenes of {table} (the {other} "
            f"split takes them all); name its scenes here, e.g. {every[-1]!r}",
            key=setting,
        )
    both = sorted(set(names) & set(split_scene_names(every, cfg, other)))
    if both:
        raise RecipeKeyError(
            f"scene {both[0]!r} is in the train and the val split ({len(both)} shared); "
            "a scene trains or validates, not both: set data.train_split and data.val_split "
            "apart",
            key=setting,
        )
    return read_nuscenes(cfg.nuscenes_root, cfg.nuscenes_version, names, tables=t)
