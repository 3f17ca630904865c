"""nuScenes' official splits, and the scenes each split of a recipe takes from a dataset.

The official lists are as nuscenes-devkit's `nuscenes/utils/splits.py` has them (kept here
because the devkit is not a dependency): `VAL_SCENES`, the 150 scenes of v1.0-trainval it
validates on (training takes the other 700, its `test` scenes ship without annotations), and
v1.0-mini's ten scenes with the two of them its `mini_val` holds out. `split_scene_names`
picks a split's scenes among a dataset's: the recipe's `data.train_split` and
`data.val_split` lists, else a synthetic export's own split, else the official validation
scenes among them, else (with a warning) the last fifth by name for validation.
"""

from __future__ import annotations

import functools
import warnings

from sparsekit.data.config import DataConfig
from sparsekit.data.nuscenes_format import VAL_PREFIX

VAL_SCENES: tuple[str, ...] = tuple(
    f"scene-{n:04d}"
    for n in (
        3, 12, 13, 14, 15, 16, 17, 18, 35, 36, 38, 39, 92, 93, 94,
        95, 96, 97, 98, 99, 100, 101, 102, 103, 104, 105, 106, 107, 108, 109,
        110, 221, 268, 269, 270, 271, 272, 273, 274, 275, 276, 277, 278, 329, 330,
        331, 332, 344, 345, 346, 519, 520, 521, 522, 523, 524, 552, 553, 554, 555,
        556, 557, 558, 559, 560, 561, 562, 563, 564, 565, 625, 626, 627, 629, 630,
        632, 633, 634, 635, 636, 637, 638, 770, 771, 775, 777, 778, 780, 781, 782,
        783, 784, 794, 795, 796, 797, 798, 799, 800, 802, 904, 905, 906, 907, 908,
        909, 910, 911, 912, 913, 914, 915, 916, 917, 919, 920, 921, 922, 923, 924,
        925, 926, 927, 928, 929, 930, 931, 962, 963, 966, 967, 968, 969, 971, 972,
        1059, 1060, 1061, 1062, 1063, 1064, 1065, 1066, 1067, 1068, 1069, 1070, 1071, 1072, 1073,
    )
)  # fmt: skip

MINI_SCENES = frozenset(
    f"scene-{n:04d}" for n in (61, 103, 553, 655, 757, 796, 916, 1077, 1094, 1100)
)
MINI_VAL = ("scene-0103", "scene-0916")


def official_val_scenes(names: list[str]) -> list[str]:
    """nuScenes' official validation scenes among `names`, in the split's order: on v1.0-mini
    the devkit's `mini_val` (two of its ten scenes; two others of them are in `val`), else its
    `val` (`VAL_SCENES`)."""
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


def listed_scenes(setting: str) -> list[str]:
    """The scene names of a split setting (`data.train_split`, `data.val_split`): comma-separated,
    each stripped of surrounding blanks; a setting of blanks and commas lists none."""
    return [n.strip() for n in setting.split(",") if n.strip()]


def split_scene_names(names: list[str], cfg: DataConfig, split: str) -> list[str]:
    """Scene names of a split: the configured lists, the synthetic export's own split,
    nuScenes' official val scenes among them (v1.0-mini's mini_val on the mini), or else the
    last 20% (by name, with a warning) for validation; training takes the rest."""
    configured = listed_scenes(cfg.val_split)
    listed = listed_scenes(cfg.train_split) if split == "train" else configured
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


__all__ = [
    "MINI_SCENES",
    "MINI_VAL",
    "VAL_SCENES",
    "listed_scenes",
    "official_val_scenes",
    "split_scene_names",
]
