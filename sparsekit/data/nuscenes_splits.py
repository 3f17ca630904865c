"""nuScenes' official splits, as nuscenes-devkit's `nuscenes/utils/splits.py` lists them (kept
here because the devkit is not a dependency): `VAL_SCENES`, the 150 scenes of v1.0-trainval it
validates on (training takes the other 700, its `test` scenes ship without annotations), and
v1.0-mini's ten scenes with the two of them its `mini_val` holds out.
"""

from __future__ import annotations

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

__all__ = ["MINI_SCENES", "MINI_VAL", "VAL_SCENES"]
