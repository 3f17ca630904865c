"""Speed profiles and path following: how synthetic agents move over a scene's time grid."""

from __future__ import annotations

import numpy as np

from sparsekit.data.roads import Polyline

DT = 0.05  # simulation step, seconds; keyframes (2 Hz) fall on every tenth step
STEPS_PER_KEYFRAME = 10


def time_grid(keyframes: int) -> np.ndarray:
    """Simulation times `[T]` in seconds covering `keyframes` keyframes at 2 Hz."""
    return np.arange((keyframes - 1) * STEPS_PER_KEYFRAME + 1) * DT


def cruise(t: np.ndarray, v0: float, accel: float, vmax: float = 15.0) -> np.ndarray:
    """Speed `[T]` starting at `v0` and changing at `accel` m/s^2, kept within [0, vmax]."""
    return np.clip(v0 + accel * t, 0.0, vmax)


def stop_at(t: np.ndarray, v0: float, t_stop: float, decel: float = 2.0) -> np.ndarray:
    """Speed `[T]`: `v0` until it brakes at `decel` to stand still at time `t_stop`."""
    t_brake = t_stop - v0 / decel
    return np.clip(np.where(t < t_brake, v0, v0 - decel * (t - t_brake)), 0.0, v0)


def start_at(t: np.ndarray, v1: float, t_go: float, accel: float = 1.5) -> np.ndarray:
    """Speed `[T]`: standing until `t_go`, then accelerating at `accel` up to `v1`."""
    return np.clip(accel * (t - t_go), 0.0, v1)


def distance(speed: np.ndarray) -> np.ndarray:
    """Distance travelled `[T]` from the first step (trapezoid rule over DT)."""
    steps = (speed[1:] + speed[:-1]) * DT / 2
    return np.concatenate([[0.0], np.cumsum(steps)])


def follow(
    path: Polyline, s: np.ndarray, d: float, reverse: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """Positions `[T, 2]` and headings `[T]` of an agent at arc lengths `s`, offset `d`.

    `reverse` agents face against the path's direction (oncoming traffic).
    """
    xy, heading = path.pose(s, d)
    return xy, heading + (np.pi if reverse else 0.0)


def velocity(xy: np.ndarray) -> np.ndarray:
    """Velocities `[T, 2]` (m/s) of positions `[T, 2]` sampled every DT."""
    return np.gradient(xy, DT, axis=0)
