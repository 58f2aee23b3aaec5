"""The one frame convention used everywhere in softfinger.

**Base frame** (all positions in ground truth, labels, observations and perception
outputs are in it, in millimetres):

- origin: the centre of the finger's base, on the backbone at arc length 0, which is
  also the fixed reference marker dot (paper Fig. 2(d));
- +z: along the straight finger, from base to tip;
- +x: "right" and +y: "down" as the embedded camera sees them: the base frame is the
  camera's optical (OpenCV) frame, x right, y down, z forward.

So the four bending directions are, as unit vectors of the tip's displacement:
up = -y, down = +y, left = -x, right = +x. A chamber is named after the direction
it bends the tip towards.

The base frame sits in the world according to ``FingerConfig.base_orientation``;
with the default "down" the finger hangs from its base, tip towards the floor
(base z = world -z, base x = world x, base y = world -y).

Bend direction (azimuth) is measured in the base x-y plane from +x ("right")
towards +y ("down"): right 0, down pi/2, left +-pi, up -pi/2.
"""

from __future__ import annotations

import numpy as np

# The direction names and label rule live with the perception pipeline, which also
# labels real recordings; the simulation shares them.
from perception.directions import DIRECTION_XY, DIRECTIONS, direction_class, nearest_direction  # noqa: F401

# Unit vectors (base frame) of the bending directions, in DIRECTIONS order.
DIRECTION_VECTORS = np.column_stack([DIRECTION_XY, np.zeros(len(DIRECTIONS))])

# World pose of the base frame for each base_orientation, as a (w, x, y, z) quaternion.
_BASE_QUATS = {
    "down": (0.0, 1.0, 0.0, 0.0),  # 180 deg about world x
    "up": (1.0, 0.0, 0.0, 0.0),
    "horizontal": (np.sqrt(0.5), 0.0, np.sqrt(0.5), 0.0),  # +90 deg about world y: base z = world x
}


def base_quat(orientation: str) -> tuple[float, float, float, float]:
    """World orientation of the base frame as a (w, x, y, z) quaternion."""
    try:
        return _BASE_QUATS[orientation]
    except KeyError:
        raise ValueError(f"base orientation must be one of {sorted(_BASE_QUATS)}, got {orientation!r}") from None


def quat_to_mat(q: tuple[float, float, float, float] | np.ndarray) -> np.ndarray:
    """3x3 rotation matrix of a (w, x, y, z) unit quaternion."""
    w, x, y, z = (float(v) for v in q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
