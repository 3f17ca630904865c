"""What each class looks like: a few coloured cuboid parts inside its 3D box.

Parts are `(x0, x1, y0, y1, z0, z1)` in fractions of the box (x along the length from -0.5
to 0.5, y across the width, z from the ground 0 to the top 1) with a colour role. Distinct
silhouettes (a car's cabin, a bus's window band, a cone's white band) make the classes
learnable from 128-pixel-high images.
"""

from __future__ import annotations

import numpy as np

Part = tuple[tuple[float, float, float, float, float, float], str]

_CAR: list[Part] = [
    ((-0.4, 0.4, -0.44, 0.44, 0.0, 0.18), "tyre"),
    ((-0.5, 0.5, -0.5, 0.5, 0.18, 0.6), "paint"),
    ((-0.3, 0.2, -0.45, 0.45, 0.6, 0.92), "glass"),
    ((-0.3, 0.16, -0.43, 0.43, 0.92, 1.0), "paint"),
]
_TRUCK: list[Part] = [
    ((-0.44, 0.44, -0.44, 0.44, 0.0, 0.16), "tyre"),
    ((0.24, 0.5, -0.5, 0.5, 0.16, 0.62), "paint"),
    ((0.26, 0.48, -0.47, 0.47, 0.62, 0.86), "glass"),
    ((-0.5, 0.22, -0.5, 0.5, 0.16, 1.0), "cargo"),
]
_BUS: list[Part] = [
    ((-0.44, 0.44, -0.46, 0.46, 0.0, 0.12), "tyre"),
    ((-0.5, 0.5, -0.5, 0.5, 0.12, 0.5), "paint"),
    ((-0.5, 0.5, -0.49, 0.49, 0.5, 0.84), "glass"),
    ((-0.5, 0.5, -0.5, 0.5, 0.84, 1.0), "paint"),
]
_TRAILER: list[Part] = [
    ((-0.48, -0.2, -0.44, 0.44, 0.0, 0.28), "tyre"),
    ((0.28, 0.36, -0.38, 0.38, 0.0, 0.28), "metal"),
    ((-0.5, 0.5, -0.5, 0.5, 0.28, 1.0), "cargo"),
]
_CONSTRUCTION: list[Part] = [
    ((-0.5, 0.2, -0.5, 0.5, 0.0, 0.16), "tyre"),
    ((-0.5, 0.2, -0.48, 0.48, 0.16, 0.52), "yellow"),
    ((-0.34, 0.08, -0.42, 0.42, 0.52, 0.94), "glass"),
    ((-0.36, 0.1, -0.44, 0.44, 0.94, 1.0), "yellow"),
    ((0.2, 0.5, -0.16, 0.16, 0.2, 0.72), "yellow"),
]
_PEDESTRIAN: list[Part] = [
    ((-0.2, 0.2, -0.32, 0.32, 0.0, 0.47), "pants"),
    ((-0.3, 0.3, -0.5, 0.5, 0.47, 0.83), "shirt"),
    ((-0.17, 0.17, -0.2, 0.2, 0.86, 1.0), "skin"),
]
_MOTORCYCLE_RIDDEN: list[Part] = [
    ((-0.5, 0.5, -0.22, 0.22, 0.0, 0.45), "paint"),
    ((-0.25, 0.12, -0.5, 0.5, 0.45, 0.86), "shirt"),
    ((-0.14, 0.06, -0.26, 0.26, 0.86, 1.0), "dark"),
]
_BICYCLE_RIDDEN: list[Part] = [
    ((-0.5, 0.5, -0.12, 0.12, 0.0, 0.52), "paint"),
    ((-0.22, 0.14, -0.5, 0.5, 0.52, 0.86), "shirt"),
    ((-0.12, 0.08, -0.25, 0.25, 0.87, 1.0), "skin"),
]
_CYCLE_PARKED: list[Part] = [
    ((-0.5, 0.5, -0.14, 0.14, 0.0, 0.75), "paint"),
    ((0.28, 0.4, -0.5, 0.5, 0.75, 1.0), "metal"),
]
_CONE: list[Part] = [
    ((-0.5, 0.5, -0.5, 0.5, 0.0, 0.08), "dark"),
    ((-0.34, 0.34, -0.34, 0.34, 0.08, 0.55), "orange"),
    ((-0.26, 0.26, -0.26, 0.26, 0.55, 0.72), "white"),
    ((-0.17, 0.17, -0.17, 0.17, 0.72, 1.0), "orange"),
]
_BARRIER: list[Part] = [
    ((-0.5, 0.5, -0.5, -0.34, 0.0, 0.3), "dark"),
    ((-0.5, 0.5, 0.34, 0.5, 0.0, 0.3), "dark"),
    ((-0.3, 0.3, -0.5, -0.17, 0.3, 1.0), "red"),
    ((-0.3, 0.3, -0.17, 0.17, 0.3, 1.0), "white"),
    ((-0.3, 0.3, 0.17, 0.5, 0.3, 1.0), "red"),
]

# Templates by (class name, has rider); cycles without a rider look different.
TEMPLATES: dict[tuple[str, bool], list[Part]] = {
    ("car", False): _CAR,
    ("truck", False): _TRUCK,
    ("bus", False): _BUS,
    ("trailer", False): _TRAILER,
    ("construction_vehicle", False): _CONSTRUCTION,
    ("pedestrian", False): _PEDESTRIAN,
    ("motorcycle", True): _MOTORCYCLE_RIDDEN,
    ("motorcycle", False): _CYCLE_PARKED,
    ("bicycle", True): _BICYCLE_RIDDEN,
    ("bicycle", False): _CYCLE_PARKED,
    ("traffic_cone", False): _CONE,
    ("barrier", False): _BARRIER,
}

# RGB colours; a role with several entries is picked per object from its style seed.
_PAINT = {
    "car": [
        (225, 225, 222),
        (168, 170, 176),
        (32, 32, 36),
        (105, 106, 112),
        (38, 68, 150),
        (160, 28, 30),
        (38, 82, 55),
        (190, 174, 138),
    ],
    "truck": [(230, 230, 228), (170, 30, 30), (30, 70, 160), (220, 180, 40)],
    "bus": [(225, 185, 30), (190, 35, 35), (30, 90, 175), (235, 235, 235)],
    "motorcycle": [(180, 20, 20), (25, 25, 28), (40, 60, 170)],
    "bicycle": [(20, 140, 200), (200, 200, 30), (160, 30, 160), (30, 30, 30)],
}
_ROLES = {
    "glass": [(42, 52, 68)],
    "tyre": [(30, 30, 32)],
    "dark": [(44, 44, 46)],
    "metal": [(140, 140, 146)],
    "white": [(238, 238, 238)],
    "orange": [(250, 105, 15)],
    "red": [(205, 28, 28)],
    "yellow": [(235, 168, 18), (238, 120, 20)],
    "cargo": [(232, 232, 232), (150, 150, 156), (175, 122, 72), (90, 110, 140)],
    "skin": [(225, 185, 150), (160, 110, 75), (110, 75, 50)],
    "shirt": [
        (200, 40, 40),
        (40, 90, 200),
        (240, 240, 240),
        (40, 160, 80),
        (230, 190, 40),
        (120, 40, 150),
        (30, 30, 30),
    ],
    "pants": [(30, 35, 60), (25, 25, 25), (150, 130, 95), (80, 80, 85)],
}
FACADES = [
    (185, 170, 150),
    (150, 150, 155),
    (150, 80, 60),
    (215, 210, 195),
    (110, 100, 95),
    (170, 140, 110),
]


def part_colours(name: str, parts: list[Part], style: int) -> np.ndarray:
    """RGB colours `[P, 3]` (float, 0-255) of an object's parts, chosen from its style seed."""
    rng = np.random.default_rng(style)
    picks: dict[str, tuple[int, int, int]] = {}
    out = []
    for _, role in parts:
        if role not in picks:
            table = _PAINT.get(name, _PAINT["car"]) if role == "paint" else _ROLES[role]
            picks[role] = table[int(rng.integers(len(table)))]
        out.append(picks[role])
    return np.asarray(out, dtype=np.float64)


def part_boxes(parts: list[Part], size: np.ndarray) -> np.ndarray:
    """Part extents `[P, 6]` in metres in the object frame (origin at the box's base centre)."""
    frac = np.array([p[0] for p in parts], dtype=np.float64)
    scale = np.array([size[0], size[0], size[1], size[1], size[2], size[2]])
    return frac * scale
