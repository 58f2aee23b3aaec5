"""The base Gymnasium environment: owns the simulated finger, stepping, observations,
disturbances and rendering. Tasks (`reach.py`, `track.py`) write only their targets.

Its class docstring is the specification every task shares (action, observation,
reward, episode end, info, keywords); each task's docstring adds its target and its
own keywords."""

from __future__ import annotations

import copy
import math
import os
from dataclasses import dataclass
from typing import Any, Callable, Mapping

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from perception.labels import MARKER_SCALE_MM
from perception.preprocess import MethodB

from ..sim.config import LIGHTING_LEVELS, FingerConfig, LightingConfig, LightingRandomization
from ..sim.finger import FingerSim, GroundTruth
from .perceived import DEFAULT_PERCEPTION_BACKEND, DEFAULT_PERCEPTION_MIRROR_AVERAGE, DEFAULT_PERCEPTION_MODEL, Perceiver
from ..sim.randomization import Randomization
from .targets import BACKBONE_STATIONS, Target
from .overlay import draw_legend, draw_polyline, outside_curves



def action_to_pressure(action: np.ndarray, max_kpa: float) -> np.ndarray:
    """Chamber pressure commands (kPa) of an action in [-1, 1]^4: -1 -> 0 kPa, +1 -> max_kpa."""
    return (np.asarray(action, dtype=np.float64) + 1.0) * 0.5 * max_kpa


def pressure_to_action(pressure_kpa: np.ndarray, max_kpa: float, dtype: Any = np.float32) -> np.ndarray:
    """The action in [-1, 1]^4 that commands `pressure_kpa`; inverse of action_to_pressure."""
    return (np.asarray(pressure_kpa, dtype=np.float64) / max_kpa * 2.0 - 1.0).astype(dtype)


def _markers_entry(markers_mm: np.ndarray) -> np.ndarray:
    """(3, 3) markers relative to the base marker, mm -> the flat observation entry (Eq. 1 scale)."""
    return (np.asarray(markers_mm).reshape(-1) / MARKER_SCALE_MM).astype(np.float32)


@dataclass(frozen=True)
class ObsMode:
    """An observation mode: the entries it adds to `target` and `pressure`, as spaces
    (from the env) and as values (from the env and the step's ground truth), and the
    entries it adds to `info` (after `build`, from the env and the ground truth)."""

    spaces: Callable[[SoftFingerEnv], dict[str, spaces.Space]]
    build: Callable[[SoftFingerEnv, GroundTruth], dict[str, np.ndarray]]
    info: Callable[[SoftFingerEnv, GroundTruth], dict[str, Any]] | None = None


def _cnn_hw(env: SoftFingerEnv) -> tuple[int, int]:
    w, h = env.finger_config.embedded_camera.cnn_input_px
    return h, w


def _state_spaces(env: SoftFingerEnv) -> dict[str, spaces.Space]:
    return {"markers": spaces.Box(-1.2, 1.2, shape=(9,), dtype=np.float32)}


def _state_obs(env: SoftFingerEnv, gt: GroundTruth) -> dict[str, np.ndarray]:
    return {"markers": _markers_entry(gt.markers_mm[1:] - gt.markers_mm[0])}


def _image_spaces(env: SoftFingerEnv) -> dict[str, spaces.Space]:
    return {"image": spaces.Box(0, 255, shape=(*_cnn_hw(env), 3), dtype=np.uint8)}


def _image_obs(env: SoftFingerEnv, gt: GroundTruth) -> dict[str, np.ndarray]:
    return {"image": env.sim.render_embedded_cnn()}


def _boundary_spaces(env: SoftFingerEnv) -> dict[str, spaces.Space]:
    return {"boundary": spaces.Box(0, 255, shape=(*_cnn_hw(env), 1), dtype=np.uint8)}


def _boundary_obs(env: SoftFingerEnv, gt: GroundTruth) -> dict[str, np.ndarray]:
    return {"boundary": (env._boundary.boundary(env.sim.render_embedded_cnn()) * 255)[..., None]}


def _perception_spaces(env: SoftFingerEnv) -> dict[str, spaces.Space]:
    assert env._perceiver is not None
    return env._perceiver.spaces()


def _perception_obs(env: SoftFingerEnv, gt: GroundTruth) -> dict[str, np.ndarray]:
    p = env._perceiver
    assert p is not None
    pressure = gt.pressure_kpa[None]
    markers, probs, unc, ok, nov = p.read(env.sim.render_embedded_cnn()[None], pressure if p.reads_pressure else None)
    cnn = cnn_unc = None
    if p.marker_filter is not None:  # one step of the episode's history (reset() started it afresh)
        cnn, cnn_unc = markers[0], (unc[0] if p.has_uncertainty else None)
        markers, ok, unc = p.filter_step(markers, pressure, probs, ok, unc, nov)
    env._perceived = (markers[0], probs[0], unc[0] if p.has_uncertainty else None, bool(ok[0]), cnn, cnn_unc)
    return p.observation(markers[0], probs[0], unc[0])


def _perception_info(env: SoftFingerEnv, gt: GroundTruth) -> dict[str, Any]:
    assert env._perceived is not None
    markers, probs, unc, ok, cnn, cnn_unc = env._perceived
    return Perceiver.info(markers, probs, gt.markers_mm[1:] - gt.markers_mm[0], unc, ok, cnn, cnn_unc)


# Observation modes: the entries each adds to `target` and `pressure`. A new mode is one row.
OBS_MODES: dict[str, ObsMode] = {
    "state": ObsMode(_state_spaces, _state_obs),
    "image": ObsMode(_image_spaces, _image_obs),
    "boundary": ObsMode(_boundary_spaces, _boundary_obs),
    "perception": ObsMode(_perception_spaces, _perception_obs, _perception_info),
}


@dataclass(frozen=True)
class Push:
    """A lateral push at the tip: `force_n` (x, y) in the base frame, from `start_s` for `duration_s`."""

    force_n: tuple[float, float]
    start_s: float
    duration_s: float

    def __post_init__(self) -> None:
        try:
            fx, fy = (float(v) for v in self.force_n)
            start, duration = float(self.start_s), float(self.duration_s)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"push needs force_n=(fx, fy) in N and numbers start_s, duration_s in s, got {self!r}") from exc
        if not (math.isfinite(fx) and math.isfinite(fy) and math.isfinite(start) and start >= 0
                and math.isfinite(duration) and duration > 0):
            raise ValueError(f"push needs finite force and start_s >= 0, duration_s > 0, got {self!r}")
        object.__setattr__(self, "force_n", (fx, fy))
        object.__setattr__(self, "start_s", start)
        object.__setattr__(self, "duration_s", duration)

    @classmethod
    def parse(cls, value: Push | Mapping[str, Any] | tuple | None) -> Push | None:
        if value is None or isinstance(value, Push):
            return value
        try:
            return cls(**value) if isinstance(value, Mapping) else cls(*value)
        except TypeError as exc:
            raise ValueError(
                f"push must be Push(force_n=(fx, fy), start_s, duration_s), a dict or a tuple of those, got {value!r}"
            ) from exc


def _lighting(lighting: str | LightingConfig, noise_std: float) -> LightingConfig:
    if isinstance(lighting, LightingConfig):
        return lighting if noise_std == 0 else LightingConfig(
            level=lighting.level,
            color_temperature_k=lighting.color_temperature_k,
            noise_std=noise_std,
            randomization=lighting.randomization,
        )
    if lighting == "random":
        return LightingConfig(noise_std=noise_std, randomization=LightingRandomization())
    if lighting in LIGHTING_LEVELS:
        return LightingConfig(level=lighting, noise_std=noise_std)  # type: ignore[arg-type]
    raise ValueError(f"lighting must be one of {LIGHTING_LEVELS}, 'random' or a LightingConfig, got {lighting!r}")


def _has_display() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


HUMAN_NEEDS_DISPLAY = (
    "render_mode='human' opens the MuJoCo viewer, which needs a display, and this machine has none "
    "(DISPLAY and WAYLAND_DISPLAY are unset); use render_mode='rgb_array' to get frames headless"
)


class SoftFingerEnv(gym.Env[dict, np.ndarray]):
    """The soft finger under chamber-pressure control: what every task shares.

    Tasks subclass it and set the target (`SoftFingerReachEnv`, `SoftFingerTrackEnv`);
    this docstring is the shared part of their specification.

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
    (33 -> `control_dt_s` = 0.033 s); `metadata["render_fps"]` is 1 / `control_dt_s`,
    rounded. `action_to_pressure` and `pressure_to_action` are the mapping.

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
    | `markers`  | `"perception"` (default) | Box(-1.2, 1.2, (9,), float32) | the CNN's markers from the `"image"` view (`perception_model`), same key, scale and frame as `"state"`: a policy trained on ground truth runs on them unchanged | 100 mm |
    | `direction_probs` | `"perception"` | Box(0, 1, (4,), float32)    | the CNN's softmax over up, down, left, right (paper Eq. 2) | - |
    | `uncertainty` | `"perception"`, models with an uncertainty head (`"loop-AP120k-bent"`, `"loop-AP120k-slim"`, `"loop-AP72k"`, `"loop-AP48k"`, `"loop-AP"`, `"loop-A"`) | Box(0, 1, (3,), float32) | the CNN's predicted RMS error of each marker (clipped at 1; 1 also for a non-finite output) | 100 mm |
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
    | `markers_pred_mm` | (3, 3) the CNN's markers, as `markers_true_mm` (`"perception"` only) |
    | `direction_pred` | the CNN's most probable direction (`"perception"` only) |
    | `perception_error_mm` | mean distance of the CNN's markers to the true ones (`"perception"` only) |
    | `perception_plausible` | False when the CNN's output cannot be the finger's (non-finite, or a marker beyond its arc length from the previous one) or the frame is unreadable (blank, or for a model with the uncertainty head a novelty above 1.5) (`"perception"` only) |
    | `perception_uncertainty_mm` | (3,) the predicted RMS error of each marker (`"perception"` with a model that has an uncertainty head): the CNN's, or with a `perception_filter` that has its own head, the filter's (plus what novelty adds) |
    | `perception_uncertainty_cnn_mm` | (3,) with a `perception_filter` (and a model with the head): the CNN's own, before the filter |
    | `markers_cnn_mm` | (3, 3) the CNN's markers before the marker filter (`"perception"` with `perception_filter`; `markers_pred_mm` and the observation hold the filtered ones) |
    | `randomization` | this episode's drawn payload, stiffness, push and light (`randomize` only) |

    `env.unwrapped.render_embedded()` returns the current 640x480 embedded image in
    every mode.

    ## Keywords

    | keyword | default | meaning |
    |---------|---------|---------|
    | `obs_mode` | `"perception"` | a key of `OBS_MODES`: `"perception"` (the sensor in the loop), `"state"` (privileged ground truth), `"image"` or `"boundary"` (see above) |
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
    | `render_mode` | None | `"rgb_array"`: outside view on a 10 mm grid with target (orange), true (blue) and perceived (magenta) curves, legend, embedded inset (`render_outside`); `"human"`: MuJoCo viewer (needs a display) |
    | `render_size` | (640, 480) | width, height of the rgb_array frame (at most 640x480) |
    | `perception_model` | `"loop-AP120k-bent"` | `"perception"` mode's CNN: a shipped name (`"loop-AP120k-bent"`, trained on 120,000 frames of the states the environments visit, the frames where the tip lies far off the axis drawn twice as often in its last 48,000, reading the frame and the measured chamber pressures; `"loop-AP120k-slim"`, that network pruned to 38 % of its multiply-adds and trained again, for 0.65-0.91 of its CNN time (one session) at 0.01-0.02 mm more mean error; `"loop-AP72k"`, `"loop-AP48k"` and `"loop-AP"`, the same kind on the first 72,000, 48,000 and 24,000; `"loop-A"`, the same from the frame alone; `"default-A"`, `"default-B"`, the paper-scale models), a model.pt or a training run folder |
    | `perception_threads` | 1 | CPU threads for that CNN's forward pass (0: one per CPU the process may run on with ONNX Runtime; torch's own setting with torch). One thread because environments usually run several to a machine (vector envs, one per worker): a thread per core in every worker oversubscribes the cores (torch's spinning threads then slow each forward many times over); a single frame gains little from a second thread |
    | `perception_backend` | `"onnxruntime"` | where that CNN runs: `"onnxruntime"` (the same network and weights exported in memory; a frame with its preprocessing in about 0.7 of torch's time on one thread, `benchmarks/bench_perception_loop.py`) or `"torch"` (`BendingPerception.forward_full`; torch's thread count set for each forward and restored after it) |
    | `perception_mirror_average` | None | True: read each frame and its three mirror images (the finger is symmetric about both bending planes) and average the four readings mapped back (`perception.inference.mirror_averaged`; on `loop-AP72k`'s rollouts 27-28 % less marker error, for four CNN readings a frame); False: read each frame once; None: as the model's metadata says (`loop-AP120k-bent`, the default model, `loop-AP120k-slim`, `loop-AP72k` and `loop-AP48k`: mirror-averaged; the other shipped models: once) |
    | `perception_filter` | None | a marker filter over time (`perception.temporal`: a shipped name, `"filter-AP120k-bent-1320"` or `"filter-AP120k-bent"` for the default model read mirror-averaged, a filter.pt or a `softfinger train-filter` folder): each step the CNN's markers are corrected from the episode's history (the last two steps' change of markers and pressures, the visible markers' running response to the pressures); the history restarts at `reset`. It must have been trained on `perception_model` read that way (refused otherwise). None: the CNN's markers as they are |
    | `randomize` | False | per-episode domain randomisation from the episode's seed: True (`Randomization()`: payload 0-50 g, stiffness 0.7-1.3, a push with probability 0.5, every lighting level with LED, ambient, colour and noise drawn; `nominal_probability` 0: the share of episodes on the nominal finger), a dict of ranges or a `Randomization`; overrides `tip_payload_g`, `stiffness_scale` and `push`, and also `lighting` and `camera_noise_std` (its own noise range) unless its `lighting_levels` is None; drawn values in `info["randomization"]` |
    """

    # "human" is offered only where the viewer can open, so checkers exercise what works here.
    metadata = {"render_modes": ["rgb_array", "human"] if _has_display() else ["rgb_array"], "render_fps": 30}

    def __init__(
        self,
        obs_mode: str = "perception",
        control_hz: float = 30.0,
        finger_config: FingerConfig | Mapping[str, Any] | None = None,
        reward_scale_mm: float = 10.0,
        ctrl_cost_weight: float = 0.0,
        success_threshold_mm: float = 2.0,
        terminate_on_success: bool = False,
        tip_payload_g: float = 0.0,
        stiffness_scale: float = 1.0,
        push: Push | Mapping[str, Any] | tuple | None = None,
        lighting: str | LightingConfig = "common",
        camera_noise_std: float = 0.0,
        render_mode: str | None = None,
        render_size: tuple[int, int] = (640, 480),
        perception_model: str | os.PathLike[str] = DEFAULT_PERCEPTION_MODEL,
        perception_threads: int = 1,
        perception_backend: str = DEFAULT_PERCEPTION_BACKEND,
        perception_mirror_average: bool | None = DEFAULT_PERCEPTION_MIRROR_AVERAGE,
        perception_filter: str | os.PathLike[str] | None = None,
        randomize: bool | Mapping[str, Any] | Randomization | None = False,
    ) -> None:
        if obs_mode not in OBS_MODES:
            raise ValueError(f"obs_mode must be one of {tuple(OBS_MODES)}, got {obs_mode!r}")
        if render_mode == "human" and not _has_display():
            raise RuntimeError(HUMAN_NEEDS_DISPLAY)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or None, got {render_mode!r}")
        for name, value in (("control_hz", control_hz), ("reward_scale_mm", reward_scale_mm),
                            ("success_threshold_mm", success_threshold_mm), ("stiffness_scale", stiffness_scale)):
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
        if not (math.isfinite(ctrl_cost_weight) and ctrl_cost_weight >= 0):
            raise ValueError(f"ctrl_cost_weight must be finite and >= 0, got {ctrl_cost_weight!r}")
        if not (math.isfinite(tip_payload_g) and tip_payload_g >= 0):
            raise ValueError(f"tip_payload_g must be finite and >= 0, got {tip_payload_g!r}")
        if isinstance(finger_config, Mapping):
            finger_config = FingerConfig.from_dict(finger_config)
        base = finger_config or FingerConfig()
        self.finger_config = base.replace(lighting=_lighting(lighting, float(camera_noise_std)))
        self.obs_mode = obs_mode
        self.render_mode = render_mode
        try:
            self.render_size = tuple(int(v) for v in render_size)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"render_size must be (width, height) in pixels, got {render_size!r}") from exc
        self.reward_scale_mm = float(reward_scale_mm)
        self.ctrl_cost_weight = float(ctrl_cost_weight)
        self.success_threshold_mm = float(success_threshold_mm)
        self.terminate_on_success = bool(terminate_on_success)
        self.tip_payload_g = float(tip_payload_g)
        self.stiffness_scale = float(stiffness_scale)
        self.push = Push.parse(push)
        self.randomization = Randomization.parse(randomize)
        self._drawn: dict[str, Any] | None = None
        # The CNN is loaded only where it is used; before the simulators, so that a model
        # that cannot read this finger's pressures is refused before any GL context exists.
        self._perceiver = (Perceiver(perception_model, perception_threads, perception_backend, perception_mirror_average,
                                     perception_filter)
                           if obs_mode == "perception" else None)
        if self._perceiver is not None and self._perceiver.needs_pressure:
            self._perceiver.set_max_kpa(self.finger_config.chambers.max_pressure_kpa, type(self).__name__)

        self.sim = FingerSim(self.finger_config)
        self.shadow = FingerSim(self.finger_config.replace(lighting=LightingConfig()))
        for s in (self.sim, self.shadow):
            s.set_tip_payload(self.tip_payload_g)
            s.set_stiffness_scale(self.stiffness_scale)
        self.frame_skip = max(1, int(round(1.0 / (control_hz * self.sim.timestep_s))))
        self.control_dt_s = self.frame_skip * self.sim.timestep_s
        if abs(1.0 / self.control_dt_s - control_hz) > 0.05 * control_hz:
            raise ValueError(
                f"control_hz={control_hz!r} is not a whole number of {self.sim.timestep_s * 1e3:g} ms physics steps "
                f"(within 5 %); the nearest rate is {1.0 / self.control_dt_s:.4g} Hz, the highest "
                f"{1.0 / self.sim.timestep_s:.4g} Hz"
            )
        if self._perceiver is not None and self._perceiver.marker_filter is not None:
            self._perceiver.marker_filter.check_rate(self.control_dt_s, type(self).__name__)
        max_w, max_h = int(self.sim.model.vis.global_.offwidth), int(self.sim.model.vis.global_.offheight)
        if not (len(self.render_size) == 2 and 1 <= self.render_size[0] <= max_w and 1 <= self.render_size[1] <= max_h):
            raise ValueError(f"render_size must be (width, height) within the off-screen buffer {max_w}x{max_h}, got {render_size!r}")
        # Frames come once per control step (as MuJoCo's Gymnasium envs: 1 / dt).
        self.metadata = {**type(self).metadata, "render_fps": max(1, int(round(1.0 / self.control_dt_s)))}
        self.max_kpa = self.sim.max_pressure_kpa
        self._boundary = MethodB()
        # markers, probabilities, uncertainty, plausible, the CNN's markers and uncertainty (with a filter)
        self._perceived: tuple[np.ndarray, np.ndarray, np.ndarray | None, bool, np.ndarray | None, np.ndarray | None] | None = None

        self.action_space = spaces.Box(-1.0, 1.0, shape=(4,), dtype=np.float32)
        self.observation_space = spaces.Dict({
            "target": spaces.Box(-1.2, 1.2, shape=(9,), dtype=np.float32),
            "pressure": spaces.Box(0.0, 1.0, shape=(4,), dtype=np.float32),
            **OBS_MODES[obs_mode].spaces(self),
        })

        self.target: Target | None = None
        self._prev_action = np.zeros(4)
        self._viewer: Any = None
        self._diverged = False
        self._last_gt: GroundTruth | None = None
        self._last_obs: dict[str, np.ndarray] = {}

    # ------------------------------------------------------------------ task hooks
    def _reset_target(self, options: Mapping[str, Any]) -> Target:
        raise NotImplementedError

    def _advance_target(self) -> Target:
        assert self.target is not None
        return self.target

    def _start_at(self, pressure_kpa: np.ndarray) -> None:
        """Start the episode settled at `pressure_kpa` instead of at rest (for tasks'
        `_reset_target`); the control cost then counts from that command."""
        self.sim.settle_to_rest(pressure_kpa)
        self._prev_action = pressure_to_action(pressure_kpa, self.max_kpa, dtype=np.float64)

    # ------------------------------------------------------------------ gymnasium API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        self._check_open("reset")
        super().reset(seed=seed)
        self.sim.reset(seed=int(self.np_random.integers(2**31)))
        self.sim.apply_tip_force([0.0, 0.0, 0.0])
        if self.randomization is not None:
            self._randomize()
        self._prev_action = -np.ones(4)  # zero pressure; _start_at may change both
        self.target = self._reset_target(options or {})
        gt = self.sim.ground_truth(BACKBONE_STATIONS)
        if self._perceiver is not None:
            self._perceiver.reset_filter()  # a new episode: the marker filter's history starts here
        obs = self._observation(gt)
        self._last_gt, self._last_obs, self._diverged = gt, obs, False
        return obs, self._info(gt, self._errors(gt), {})

    def step(self, action: np.ndarray):
        self._check_open("step")
        if self.target is None:
            raise RuntimeError("call reset() before step()")
        raw = np.asarray(action)
        if raw.shape != (4,) or raw.dtype.kind not in "iuf" or not np.all(np.isfinite(raw)):
            raise ValueError(
                "action must be an array of shape (4,) of finite real numbers (up, down, left, right; "
                f"values outside [-1, 1] are clipped), got {raw.dtype} array of shape {raw.shape}: {action!r}"
            )
        if self._diverged:
            raise RuntimeError("the physics diverged and ended the episode (info['physics_diverged']); call reset()")
        a = np.clip(raw.astype(np.float64), -1.0, 1.0)
        self.sim.set_pressure_command(action_to_pressure(a, self.max_kpa))
        self._apply_push()
        self.sim.step(self.frame_skip)
        self.target = self._advance_target()
        diverged = self.sim.has_diverged()
        if diverged:
            # The state is no longer a finger (NaN or exploding): end the episode on the
            # last valid state, so no observation, reward or info holds NaN.
            self._diverged = True
            gt = self._last_gt
            obs = {k: v.copy() for k, v in self._last_obs.items()}
        else:
            gt = self.sim.ground_truth(BACKBONE_STATIONS)
            obs = self._observation(gt)
            self._last_gt, self._last_obs = gt, obs
        errors = self._errors(gt)
        terms = self._reward_terms(errors, a)
        self._prev_action = a
        reward = float(sum(terms.values()))
        info = self._info(gt, errors, terms)
        info["physics_diverged"] = diverged
        terminated = bool(diverged or (self.terminate_on_success and info["is_success"]))
        if self.render_mode == "human":
            self.render()
        return obs, reward, terminated, False, info

    def _randomize(self) -> None:
        """Draw this episode's disturbances (from the episode's seed) and apply them."""
        assert self.randomization is not None
        drawn = self.randomization.draw(self.np_random)
        for s in (self.sim, self.shadow):
            s.set_tip_payload(drawn["tip_payload_g"])
            s.set_stiffness_scale(drawn["stiffness_scale"])
        self.push = Push.parse(drawn["push"])
        if drawn["lighting_level"] is not None:
            self.sim.set_lighting(self.randomization.lighting_config(drawn["lighting_level"], self.finger_config.lighting.noise_std))
        light = self.sim.lighting
        drawn["lighting"] = {"level": light.level, "led_scale": light.led_scale, "ambient": light.ambient,
                             "color_temperature_k": light.color_temperature_k, "noise_std": light.noise_std}
        self._drawn = drawn

    def _apply_push(self) -> None:
        if self.push is None:
            return
        t = self.sim.time_s
        on = self.push.start_s <= t < self.push.start_s + self.push.duration_s
        fx, fy = self.push.force_n if on else (0.0, 0.0)
        self.sim.apply_tip_force([fx, fy, 0.0])

    # ------------------------------------------------------------------ observation, reward, info
    def _observation(self, gt: GroundTruth) -> dict[str, np.ndarray]:
        assert self.target is not None
        return {
            "target": _markers_entry(self.target.markers_mm),
            "pressure": np.clip(gt.pressure_kpa / self.max_kpa, 0.0, 1.0).astype(np.float32),
            **OBS_MODES[self.obs_mode].build(self, gt),
        }

    def _errors(self, gt: GroundTruth) -> dict[str, float]:
        assert self.target is not None
        markers = gt.markers_mm[1:] - gt.markers_mm[0]
        err = np.linalg.norm(markers - self.target.markers_mm, axis=1)
        return {
            "marker_error_mm": float(err.mean()),
            "tip_error_mm": float(err[-1]),
            "shape_error_mm": float(np.linalg.norm(gt.backbone_mm - self.target.backbone_mm, axis=1).mean()),
        }

    def _reward_terms(self, errors: Mapping[str, float], action: np.ndarray) -> dict[str, float]:
        return {
            "reward_marker": -errors["marker_error_mm"] / self.reward_scale_mm,
            "reward_ctrl": -self.ctrl_cost_weight * float(np.sum((action - self._prev_action) ** 2)),
        }

    def _info(self, gt: GroundTruth, e: Mapping[str, float], terms: Mapping[str, float]) -> dict[str, Any]:
        assert self.target is not None
        return {
            **e,
            "markers_true_mm": (gt.markers_mm[1:] - gt.markers_mm[0]).copy(),
            "target_markers_mm": self.target.markers_mm.copy(),
            "pressure_kpa": gt.pressure_kpa.copy(),
            "direction_true": gt.direction,
            "bend_angle_deg": math.degrees(gt.bend_angle_rad),
            "is_success": bool(e["marker_error_mm"] <= self.success_threshold_mm),
            **terms,
            **(mode.info(self, gt) if (mode := OBS_MODES[self.obs_mode]).info else {}),
            **({"randomization": copy.deepcopy(self._drawn)} if self._drawn is not None else {}),
        }

    # ------------------------------------------------------------------ rendering
    def render_embedded(self) -> np.ndarray:
        """The current 640x480 embedded-camera image (uint8 RGB), in every observation mode."""
        self._check_open("render_embedded")
        return self.sim.render_embedded()

    def render(self) -> np.ndarray | None:
        self._check_open("render")
        if self.render_mode == "rgb_array":
            return self._composite_frame()
        if self.render_mode == "human":
            return self._render_human()
        return None

    def _composite_frame(self) -> np.ndarray:
        w, h = self.render_size
        return self.render_outside(w, h, inset=True)

    def render_outside(self, width: int = 640, height: int = 480, inset: bool = True, legend: bool = True) -> np.ndarray:
        """The outside view (`render_mode="rgb_array"`'s frame): the finger on a stage with a
        10 mm grid, seen three-quarter from between the right and down bending planes, with
        the target (orange), true (blue) and, in the perceived mode, perceived (magenta)
        Bezier curves; `inset` puts the CNN's view of the embedded camera in the top
        left corner, `legend` names the curves (frames of 400x240 and more).
        (height, width, 3) uint8."""
        self._check_open("render_outside")
        if self.target is None:
            raise RuntimeError("call reset() before rendering")
        curves = outside_curves(self)
        frame = self.sim.render_overview(width, height)
        for _, pts, rgba, line_px in curves:
            draw_polyline(frame, self.sim.overview_pixels(pts, width, height), rgba, line_px)
        if inset:
            view = self.sim.render_embedded_cnn()
            ih, iw = min(view.shape[0], height), min(view.shape[1], width)
            frame[:ih, :iw] = view[:ih, :iw]
        if legend and width >= 400 and height >= 240:  # no room for it in a thumbnail
            draw_legend(frame, [(label, rgba) for label, _, rgba, _ in curves] + [("grid: 10 mm", None)])
        return frame

    def _render_human(self) -> None:
        if not _has_display():
            raise RuntimeError(HUMAN_NEEDS_DISPLAY)
        if self._viewer is None:
            import mujoco.viewer

            self._viewer = mujoco.viewer.launch_passive(self.sim.model, self.sim.data)
        self._viewer.sync()
        return None

    def close(self) -> None:
        if self._viewer is not None:
            self._viewer.close()
            self._viewer = None
        self.sim.close()
        self.shadow.close()
        self._closed = True

    def _check_open(self, what: str) -> None:
        if getattr(self, "_closed", False):
            raise RuntimeError(f"{what}() on a closed environment; make a new one")

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_viewer"] = None
        return state
