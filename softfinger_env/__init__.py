"""softfinger_env: a MuJoCo simulation of the vision-sensed soft robotic finger.

Importing this package picks a headless OpenGL backend (EGL) when no display is
present and ``MUJOCO_GL`` is unset; import it before ``mujoco`` for that to apply.
"""

from __future__ import annotations

from .sim.gl import configure_headless_gl

configure_headless_gl()

from .sim.config import (  # noqa: E402
    CHAMBERS,
    LIGHTING_LEVELS,
    ChamberConfig,
    EmbeddedCameraConfig,
    FingerConfig,
    GeometryConfig,
    LabelCameraConfig,
    LightingConfig,
    LightingRandomization,
    MaterialConfig,
    PhysicsConfig,
)
from .sim.finger import FingerSim, GroundTruth  # noqa: E402
from .sim.frames import DIRECTIONS  # noqa: E402

__version__ = "0.29.0"

from .envs import (  # noqa: E402
    OBS_MODES,
    Push,
    SoftFingerEnv,
    SoftFingerReachEnv,
    SoftFingerTrackEnv,
    register_envs,
)

register_envs()

__all__ = [
    "CHAMBERS",
    "DIRECTIONS",
    "LIGHTING_LEVELS",
    "OBS_MODES",
    "Push",
    "SoftFingerEnv",
    "SoftFingerReachEnv",
    "SoftFingerTrackEnv",
    "ChamberConfig",
    "EmbeddedCameraConfig",
    "FingerConfig",
    "FingerSim",
    "GeometryConfig",
    "GroundTruth",
    "LabelCameraConfig",
    "LightingConfig",
    "LightingRandomization",
    "MaterialConfig",
    "PhysicsConfig",
]
