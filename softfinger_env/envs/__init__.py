"""Gymnasium environments on the simulated finger, registered on `import softfinger_env`."""

from __future__ import annotations

import gymnasium as gym

from .base import OBS_MODES, ObsMode, Push, SoftFingerEnv, action_to_pressure, pressure_to_action
from .reach import SoftFingerReachEnv
from .track import TRAJECTORIES, SoftFingerTrackEnv

# Control runs at 0.033 s a step (33 physics steps of 1 ms).
REACH_STEPS = 91  # 3.0 s
TRACK_STEPS = 303  # 10.0 s


# The ids are made through these functions, not the classes. `gym.make` reads the entry
# point's `metadata["render_modes"]` to decide which modes it emulates with a wrapper; the
# classes leave "human" out where there is no display (so checkers test what works here),
# and `gym.make` would then put pygame's HumanRendering in between, failing with pygame's
# error at the first render. The functions declare the modes the constructor accepts:
# "human" reaches the env (MuJoCo viewer, or the project's "needs a display" error), and
# "rgb_array_list" is still emulated from "rgb_array" by Gymnasium's RenderCollection.
_CONSTRUCTOR_RENDER_MODES = ["rgb_array", "human"]


def make_reach(**kwargs) -> SoftFingerReachEnv:
    """`SoftFingerReachEnv(**kwargs)`: the entry point of SoftFingerReach-v0."""
    return SoftFingerReachEnv(**kwargs)


def make_track(**kwargs) -> SoftFingerTrackEnv:
    """`SoftFingerTrackEnv(**kwargs)`: the entry point of SoftFingerTrack-v0."""
    return SoftFingerTrackEnv(**kwargs)


for _make, _cls in ((make_reach, SoftFingerReachEnv), (make_track, SoftFingerTrackEnv)):
    _make.metadata = {**_cls.metadata, "render_modes": _CONSTRUCTOR_RENDER_MODES}  # type: ignore[attr-defined]


def register_envs() -> None:
    """Register SoftFingerReach-v0 and SoftFingerTrack-v0 (idempotent)."""
    for env_id, entry, steps in (
        ("SoftFingerReach-v0", "softfinger_env.envs:make_reach", REACH_STEPS),
        ("SoftFingerTrack-v0", "softfinger_env.envs:make_track", TRACK_STEPS),
    ):
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=entry, max_episode_steps=steps)


__all__ = [
    "OBS_MODES",
    "ObsMode",
    "Push",
    "SoftFingerEnv",
    "SoftFingerReachEnv",
    "SoftFingerTrackEnv",
    "TRAJECTORIES",
    "action_to_pressure",
    "pressure_to_action",
    "register_envs",
]
