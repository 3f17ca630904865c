"""The objects of the synthetic world: class sizes, attributes, and one agent's track."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sparsekit.classes import DETECTION_CLASSES

CLASS_SIZES: dict[str, tuple[float, float, float]] = {
    "car": (4.63, 1.95, 1.73),
    "truck": (6.93, 2.51, 2.84),
    "bus": (10.9, 2.94, 3.47),
    "trailer": (12.3, 2.90, 3.87),
    "construction_vehicle": (6.40, 2.85, 3.20),
    "pedestrian": (0.73, 0.67, 1.77),
    "motorcycle": (2.11, 0.77, 1.47),
    "bicycle": (1.70, 0.60, 1.28),
    "traffic_cone": (0.41, 0.41, 1.07),
    "barrier": (0.50, 2.53, 0.98),
}
VEHICLES = ("car", "truck", "bus", "trailer", "construction_vehicle")
CYCLES = ("motorcycle", "bicycle")
EGO_SIZE = (4.08, 1.73)  # length, width of the ego car (a Renault Zoe, as in nuScenes)


@dataclass
class Agent:
    """One object over the scene's time grid.

    Attributes:
        label: class id (index into DETECTION_CLASSES).
        size: (l, w, h) in metres.
        xy: global positions `[T, 2]` of the box centre.
        yaw: global headings `[T]`.
        speed: `[T]` m/s.
        kind: "parked", "driving", "walking", "riding" or "static".
        style: seed of its appearance (colours).
    """

    label: int
    size: np.ndarray
    xy: np.ndarray
    yaw: np.ndarray
    speed: np.ndarray
    kind: str
    style: int

    @property
    def name(self) -> str:
        return DETECTION_CLASSES[self.label]

    def attribute(self, step: int) -> str:
        """The nuScenes attribute at a time step ("" for cones and barriers)."""
        name, moving = self.name, self.speed[step] > 0.3
        if name in VEHICLES:
            if self.kind == "parked":
                return "vehicle.parked"
            return "vehicle.moving" if moving else "vehicle.stopped"
        if name == "pedestrian":
            return "pedestrian.moving" if moving else "pedestrian.standing"
        if name in CYCLES:
            return "cycle.with_rider" if self.kind == "riding" else "cycle.without_rider"
        return ""
