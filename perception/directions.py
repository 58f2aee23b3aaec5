"""The four bending directions and their labels: one definition for the whole project.

Directions are named as the embedded camera sees them, in the finger's base frame
(x right, y down, z along the finger): up = -y, down = +y, left = -x, right = +x.
"""

from __future__ import annotations

import numpy as np

DIRECTIONS: tuple[str, ...] = ("up", "down", "left", "right")
# Unit vectors of the directions in the base x-y plane, in DIRECTIONS order.
DIRECTION_XY = np.array([[0.0, -1.0], [0.0, 1.0], [-1.0, 0.0], [1.0, 0.0]])


def nearest_direction(displacement: np.ndarray) -> int:
    """Index into DIRECTIONS of the direction closest to a base-frame displacement (x, y, ...)."""
    return int(np.argmax(DIRECTION_XY @ np.asarray(displacement, dtype=np.float64)[:2]))


def direction_class(displacement_mm: np.ndarray, min_displacement_mm: float = 2.0, diagonal_margin_deg: float = 5.0) -> int:
    """Direction label of a bend for the CNN, from the tip's sideways displacement from
    rest: the index of the nearest of up/down/left/right, or -1 where none is defined --
    the tip within `min_displacement_mm` of rest, or its azimuth within
    `diagonal_margin_deg` of a diagonal, where two directions are equally right."""
    d = np.asarray(displacement_mm, dtype=np.float64)[:2]
    if float(np.hypot(d[0], d[1])) < min_displacement_mm:
        return -1
    az = float(np.degrees(np.arctan2(d[1], d[0])) % 90.0)  # 0 on an axis, 45 on a diagonal
    if abs(az - 45.0) < diagonal_margin_deg:
        return -1
    return nearest_direction(d)


def direction_name(index: int) -> str:
    """The name of a direction class, "none" for -1."""
    return DIRECTIONS[index] if index >= 0 else "none"


# Direction indices under a left-right and an up-down mirror of the view (up, down, left,
# right; -1, a straight finger, stays). The chambers are in the directions' order
# (perception.model.CHAMBERS), so a mirror permutes them the same way. Each is its own inverse.
MIRROR_LEFT_RIGHT = np.array([0, 1, 3, 2, -1])
MIRROR_UP_DOWN = np.array([1, 0, 2, 3, -1])


def mirror_pressure(pressure: np.ndarray, flip_h: np.ndarray, flip_v: np.ndarray) -> np.ndarray:
    """Chamber pressures (N, 4: up, down, left, right) of the mirrored fingers: left and
    right swapped where `flip_h`, up and down where `flip_v`. A copy."""
    p = np.array(pressure, copy=True)
    flip_h, flip_v = np.asarray(flip_h, bool), np.asarray(flip_v, bool)
    p[flip_h] = p[flip_h][:, MIRROR_LEFT_RIGHT[:4]]
    p[flip_v] = p[flip_v][:, MIRROR_UP_DOWN[:4]]
    return p
