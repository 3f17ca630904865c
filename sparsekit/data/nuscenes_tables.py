"""The JSON tables of a nuScenes dataset version, loaded and checked without the devkit.

`Tables` loads the tables the reader needs (`REQUIRED`) from `<root>/<version>/`, each a
UTF-8 JSON list of records, and indexes each by token (scene names must be unique too);
`Tables.get` follows a reference, refusing one to a record that does not exist.
`check_records` holds every record to the fields the reader uses (`FIELDS`, and `OPTIONAL`
where a record carries them, a synthetic export's `velocity`, `future` and `ego_future`
among them), each of a kind in `KINDS`. `check_table_folder` is what `sparsekit check` looks
at without reading the tables; `check_annotation_links` checks that the annotations'
references exist and that their `prev` and `next` links form chains of one instance each.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from sparsekit.data.config import MAX_METRES, check_version_name
from sparsekit.data.nuscenes_format import VISIBILITY_LEVELS
from sparsekit.data.scene import FUTURE_STEPS
from sparsekit.errors import UserError, not_utf8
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
MAX_TIMESTAMP = 2**53  # microseconds (about the year 2255)


def _is_text(v: Any) -> bool:
    return isinstance(v, str)


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _is_timestamp(v: Any) -> bool:
    # Microseconds since 1970, as nuScenes writes them: up to 2^53, where the float64 seconds
    # the memory's time steps come from are still exact to a few microseconds.
    return _is_number(v) and 0 <= v <= MAX_TIMESTAMP


def is_vector(v: Any, n: int, finite: bool = True) -> bool:
    """A list of `n` numbers (booleans are not), all finite unless `finite` is False."""
    ok = isinstance(v, list) and len(v) == n
    ok = ok and all(isinstance(x, int | float) and not isinstance(x, bool) for x in v)
    return ok and (not finite or all(map(math.isfinite, v)))


def _is_quaternion(v: Any) -> bool:
    # A squared norm that underflows (or overflows) is what scipy refuses as a zero quaternion.
    return is_vector(v, 4) and 0 < math.fsum(float(x) * float(x) for x in v) < math.inf


def _is_metres(v: Any) -> bool:
    return is_vector(v, 3) and all(abs(x) <= MAX_METRES for x in v)


def _is_velocity(v: Any) -> bool:
    return is_vector(v, 3, finite=False) and all(math.isnan(x) or abs(x) <= MAX_METRES for x in v)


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


def check_annotation_links(t: Tables) -> None:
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
