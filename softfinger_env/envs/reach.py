"""SoftFingerReach-v0 and SoftFingerTrack-v0."""

from __future__ import annotations

from typing import Any, Mapping

from .base import SoftFingerEnv
from .targets import SETTLE_S, TRAJECTORIES, MovingTarget, Target, sample_reachable_pressure, steady_state

_SPEC = """
    ## Action space

    `Box(-1, 1, (4,), float32)`: the pressure commands of the four chambers, mapped
    linearly to `[0, P_max]` (`P_max` = 100 kPa by default). Each chamber's measured
    pressure follows its command through a first-order valve (50 ms).

    | index | chamber | bends the tip towards | command at -1 / +1 |
    |-------|---------|-----------------------|--------------------|
    | 0     | up      | base -y               | 0 kPa / P_max      |
    | 1     | down    | base +y               | 0 kPa / P_max      |
    | 2     | left    | base -x               | 0 kPa / P_max      |
    | 3     | right   | base +x               | 0 kPa / P_max      |

    Control runs at `control_hz` (30 Hz, the camera's rate): each step holds the
    command for `frame_skip` = round(1 / (control_hz * 1 ms)) physics steps
    (33 -> `control_dt_s` = 0.033 s).

    ## Observation space

    A `Dict`. Markers are the three moving marker dots (40, 70, 100 mm along the
    finger) relative to the fixed base marker, in the base frame (x right, y down,
    z along the finger, as the embedded camera sees it), normalised as in paper
    Eq. 1 with the scale l = 100 mm (the finger's length), flattened (m1x, m1y, m1z,
    m2x, ...).

    | key        | modes         | space                               | content                                         | unit      |
    |------------|---------------|-------------------------------------|-------------------------------------------------|-----------|
    | `target`   | all           | Box(-1.2, 1.2, (9,), float32)       | target markers                                  | 100 mm    |
    | `pressure` | all           | Box(0, 1, (4,), float32)            | measured chamber pressures / P_max              | P_max     |
    | `markers`  | `"state"`     | Box(-1.2, 1.2, (9,), float32)       | true markers (privileged ground truth)          | 100 mm    |
    | `image`    | `"image"`     | Box(0, 255, (115, 224, 3), uint8)   | embedded camera, the paper's CNN input (crop of the 640x480 frame scaled to 224x115, rendered directly at that size) | RGB |
    | `boundary` | `"boundary"`  | Box(0, 255, (115, 224, 1), uint8)   | method-B boundary image of that view: 255 on colour-region boundaries, 0 elsewhere | - |

    ## Reward

    `reward = reward_marker + reward_ctrl`, with
    `reward_marker = -marker_error_mm / reward_scale_mm` (mean distance between the
    true and target moving markers) and
    `reward_ctrl = -ctrl_cost_weight * ||a_t - a_{t-1}||^2`. Both terms are in `info`.

    ## Episode end

    Truncation after `max_episode_steps` (registered: Reach 91 steps = 3.0 s, Track
    303 steps = 10.0 s), left to Gymnasium's TimeLimit. Termination only if
    `terminate_on_success=True` and `is_success`, or if the physics diverges
    (`info["physics_diverged"]`).

    ## Info

    | key | content |
    |-----|---------|
    | `marker_error_mm` | mean distance of the three moving markers, true vs target |
    | `tip_error_mm` | distance of the tip marker, true vs target |
    | `shape_error_mm` | mean distance of true vs target backbone at 20 arc-length stations |
    | `markers_true_mm` | (3, 3) true markers relative to the base marker, base frame |
    | `target_markers_mm` | (3, 3) target markers, same frame |
    | `pressure_kpa` | (4,) measured chamber pressures |
    | `direction_true` | nearest of up/down/left/right to the tip's sideways displacement from rest; "none" within 0.5 mm of rest |
    | `bend_angle_deg` | angle between tip tangent and base axis |
    | `is_success` | `marker_error_mm <= success_threshold_mm` (2 mm) |
    | `reward_marker`, `reward_ctrl` | reward terms; they sum to the reward |
    | `physics_diverged` | MuJoCo reported instability (step only) |

    `env.unwrapped.render_embedded()` returns the current 640x480 embedded image in
    every mode.

    ## Keywords

    | keyword | default | meaning |
    |---------|---------|---------|
    | `obs_mode` | `"state"` | `"state"`, `"image"` or `"boundary"` (see above) |
    | `control_hz` | 30.0 | control (and camera) rate |
    | `finger_config` | `FingerConfig()` | the simulated finger (dict or FingerConfig) |
    | `reward_scale_mm` | 10.0 | marker error giving a reward of -1 |
    | `ctrl_cost_weight` | 0.0 | weight of the action-change penalty |
    | `success_threshold_mm` | 2.0 | success when the mean marker error is at most this |
    | `terminate_on_success` | False | end the episode on success |
    | `tip_payload_g` | 0.0 | point mass hung at the tip, grams |
    | `stiffness_scale` | 1.0 | bending stiffness (and damping) relative to nominal |
    | `push` | None | `Push(force_n=(fx, fy), start_s, duration_s)`: lateral force at the tip, N, base frame |
    | `lighting` | `"common"` | `"dark"`, `"a_bit_dark"`, `"common"`, `"bright"`, `"random"` (seeded per episode), or a LightingConfig |
    | `camera_noise_std` | 0.0 | Gaussian sensor noise, 8-bit grey levels |
    | `render_mode` | None | `"rgb_array"`: outside view with target (orange) and true (cyan) curves, embedded inset; `"human"`: MuJoCo viewer (needs a display) |
    | `render_size` | (480, 480) | width, height of the rgb_array frame |
"""


class SoftFingerReachEnv(SoftFingerEnv):
    __doc__ = """Reach and hold a target bend curve with the four chamber pressures.

    Each episode draws a target bend from the reachable set: admissible pressures
    (a net command uniform over (right - left, down - up) in [-1, 1]^2 of P_max) are
    simulated to steady state on a shadow copy of the finger with the same payload
    and stiffness, so every target can be reached. The finger starts at rest
    (`reset(options={"initial": "random"})` starts it at another reachable bend).
    The target curve is the paper's Bezier curve (Eq. 6) through the base marker
    and the three target markers.
    """ + _SPEC + """
    ## Version history

    - v0: first version.
    """

    def _reset_target(self, options: Mapping[str, Any]) -> Target:
        initial = options.get("initial", "rest")
        if initial not in ("rest", "random"):
            raise ValueError(f"options['initial'] must be 'rest' or 'random', got {initial!r}")
        target = steady_state(self.shadow, sample_reachable_pressure(self.np_random, self.max_kpa))
        if initial == "random":
            start = sample_reachable_pressure(self.np_random, self.max_kpa)
            self.sim.settle_at(start, SETTLE_S)
            self._prev_action = start / self.max_kpa * 2 - 1
        return target


class SoftFingerTrackEnv(SoftFingerEnv):
    __doc__ = """Track a moving target bend curve with the four chamber pressures.

    The target follows a scripted pressure trajectory on a shadow copy of the finger
    (same payload and stiffness, no pushes), advanced in lockstep with the controlled
    finger, so the target is always reachable. `trajectory` picks it:

    | trajectory | motion |
    |------------|--------|
    | `"sweep"` | out to up, down, left and right in turn and back to rest, 2.5 s each, amplitude 50-100 % of P_max |
    | `"circle"` | the tip circles the rest axis, 4 s a turn, either way, net command 30-80 % of P_max, ramped in over 1 s |
    | `"random_walk"` | a slow random walk of the net command inside [-1, 1]^2 |

    Amplitudes, phases and walks are drawn from the episode's seed.
    """ + _SPEC + """
    | `trajectory` | `"sweep"` | `"sweep"`, `"circle"` or `"random_walk"` |

    ## Version history

    - v0: first version.
    """

    def __init__(self, trajectory: str = "sweep", **kwargs: Any) -> None:
        if trajectory not in TRAJECTORIES:
            raise ValueError(f"trajectory must be one of {sorted(TRAJECTORIES)}, got {trajectory!r}")
        self.trajectory = trajectory
        self._moving: MovingTarget | None = None
        super().__init__(**kwargs)

    def _reset_target(self, options: Mapping[str, Any]) -> Target:
        path = TRAJECTORIES[self.trajectory](self.np_random, self.max_kpa)
        self._moving = MovingTarget(self.shadow, path)
        return self._moving.current

    def _advance_target(self) -> Target:
        assert self._moving is not None
        return self._moving.advance(self.frame_skip)

