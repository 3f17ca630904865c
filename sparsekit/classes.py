"""The ten nuScenes detection classes and the box layout used throughout sparsekit."""

from __future__ import annotations

# Order as in the official detection config (detection_cvpr_2019); class ids index this tuple.
DETECTION_CLASSES: tuple[str, ...] = (
    "car",
    "truck",
    "bus",
    "trailer",
    "construction_vehicle",
    "pedestrian",
    "motorcycle",
    "bicycle",
    "traffic_cone",
    "barrier",
)

# Boxes inside sparsekit are rows `[x, y, z, l, w, h, yaw, vx, vy]` in the ego frame: centre
# in metres (z at the box centre), length along the heading, yaw about +z in radians from +x,
# velocity in m/s. The nuScenes submission format stores size as [w, l, h] instead.
BOX_FIELDS: tuple[str, ...] = ("x", "y", "z", "l", "w", "h", "yaw", "vx", "vy")
