"""Reading a nuScenes dataset (v1.0-mini, v1.0-trainval, or a synthetic export) without the devkit.

Keyframes only, as `SceneRecord`s, from the tables `nuscenes_tables` loads and checks; what a
record alone cannot show (each scene's chain of samples, one keyframe per channel, the cameras'
intrinsics and images, the categories and attributes) is checked as the scenes are read.
`nuscenes_split` reads the train or val split a recipe names (the scenes that
`nuscenes_splits.split_scene_names` picks), refusing a scene list that names a scene the
tables do not hold, an empty split, or a scene in both splits.

Annotations are global in nuScenes; they come out in the ego frame of the sample (the LIDAR_TOP
keyframe's ego pose, or the first camera's where there is no lidar).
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

from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image, UnidentifiedImageError

from sparsekit.classes import DETECTION_CLASSES
from sparsekit.data.cameras import CAMERA_NAMES
from sparsekit.data.config import DataConfig
from sparsekit.data.nuscenes_format import CATEGORY_TO_CLASS
from sparsekit.data.nuscenes_splits import listed_scenes, split_scene_names
from sparsekit.data.nuscenes_tables import Tables, check_annotation_links, is_vector
from sparsekit.data.poses import invert, quaternion_matrix, transform
from sparsekit.data.scene import ATTRIBUTES, FUTURE_STEPS, SceneRecord
from sparsekit.errors import RecipeKeyError, UserError

RACK = "static_object.bicycle_rack"  # the devkit leaves bicycles and motorcycles in one out
MAX_VELOCITY_GAP = 1.5  # seconds, as in the devkit's box_velocity
# Below this |cos| of the ego's tilt (its z axis all but level) the ground-plane block of its
# rotation is all but singular: headings and velocities then take its transpose.
MIN_GROUND_COS = 1e-6
# The smallest size float32 holds as a normal number: below it a box's size is 0 in the batch.
MIN_METRES = float(np.finfo(np.float32).tiny)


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
    if not (isinstance(k, list) and len(k) == 3 and all(is_vector(r, 3) for r in k)):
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
    check_annotation_links(t)  # after the chains: it compares the samples' times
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
        listed = listed_scenes(getattr(cfg, f"{side}_split"))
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
