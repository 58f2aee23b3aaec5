"""Gymnasium environments on the simulated finger, registered on `import softfinger_env`."""

from __future__ import annotations

import gymnasium as gym

from .base import OBS_MODES, ObsMode, Push, SoftFingerEnv, action_to_pressure, pressure_to_action
from .reach import SoftFingerReachEnv
from .track import TRAJECTORIES, SoftFingerTrackEnv

# Control runs at 0.033 s a step (33 physics steps of 1 ms).
REACH_STEPS = 91  # 3.0 s
TRACK_STEPS = 303  # 10.0 s


# The ids are made through these functions, not the classes: `gym.make` reads a class's
# render modes and, when "human" is missing (headless, see `SoftFingerEnv.metadata`),
# silently wraps the env in pygame's HumanRendering, which then fails with pygame's error
# at the first render. Through a function, `render_mode="human"` reaches the env, which
# opens the MuJoCo viewer or says that it needs a display.
def make_reach(**kwargs) -> SoftFingerReachEnv:
    """`SoftFingerReachEnv(**kwargs)`: the entry point of SoftFingerReach-v0."""
    return SoftFingerReachEnv(**kwargs)


def make_track(**kwargs) -> SoftFingerTrackEnv:
    """`SoftFingerTrackEnv(**kwargs)`: the entry point of SoftFingerTrack-v0."""
    return SoftFingerTrackEnv(**kwargs)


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
