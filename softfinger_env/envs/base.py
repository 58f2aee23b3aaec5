"""The base Gymnasium environment: owns the simulated finger, stepping, observations,
disturbances and rendering. Tasks (Reach, Track) write only their targets."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Any, Mapping

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from perception.curve import bezier_curve
from perception.preprocess import MethodB

from ..sim.config import LIGHTING_LEVELS, FingerConfig, LightingConfig, LightingRandomization
from ..sim.finger import FingerSim, GroundTruth
from .targets import BACKBONE_STATIONS, Target

OBS_MODES: tuple[str, ...] = ("state", "image", "boundary")
MARKER_SCALE_MM = 100.0  # paper Eq. 1 scale coefficient l: markers / finger length


@dataclass(frozen=True)
class Push:
    """A lateral push at the tip: `force_n` (x, y) in the base frame, from `start_s` for `duration_s`."""

    force_n: tuple[float, float]
    start_s: float
    duration_s: float

    @classmethod
    def parse(cls, value: Push | Mapping[str, Any] | tuple | None) -> Push | None:
        if value is None or isinstance(value, Push):
            return value
        try:
            push = cls(**value) if isinstance(value, Mapping) else cls(*value)
        except TypeError as exc:
            raise ValueError(
                f"push must be Push(force_n=(fx, fy), start_s, duration_s), a dict or a tuple of those, got {value!r}"
            ) from exc
        fx, fy = (float(v) for v in push.force_n)
        if not (math.isfinite(fx) and math.isfinite(fy) and push.start_s >= 0 and push.duration_s > 0):
            raise ValueError(f"push needs finite force and start_s >= 0, duration_s > 0, got {value!r}")
        return cls((fx, fy), float(push.start_s), float(push.duration_s))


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
    """Base class; see SoftFingerReachEnv and SoftFingerTrackEnv for the full specification."""

    # "human" is offered only where the viewer can open, so checkers exercise what works here.
    metadata = {"render_modes": ["rgb_array", "human"] if _has_display() else ["rgb_array"], "render_fps": 30}

    def __init__(
        self,
        obs_mode: str = "state",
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
        render_size: tuple[int, int] = (480, 480),
    ) -> None:
        if obs_mode not in OBS_MODES:
            raise ValueError(f"obs_mode must be one of {OBS_MODES}, got {obs_mode!r}")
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
        self.render_size = tuple(int(v) for v in render_size)
        self.reward_scale_mm = float(reward_scale_mm)
        self.ctrl_cost_weight = float(ctrl_cost_weight)
        self.success_threshold_mm = float(success_threshold_mm)
        self.terminate_on_success = bool(terminate_on_success)
        self.tip_payload_g = float(tip_payload_g)
        self.stiffness_scale = float(stiffness_scale)
        self.push = Push.parse(push)

        self.sim = FingerSim(self.finger_config)
        self.shadow = FingerSim(self.finger_config.replace(lighting=LightingConfig()))
        for s in (self.sim, self.shadow):
            s.set_tip_payload(self.tip_payload_g)
            s.set_stiffness_scale(self.stiffness_scale)
        self.frame_skip = max(1, int(round(1.0 / (control_hz * self.sim.timestep_s))))
        self.control_dt_s = self.frame_skip * self.sim.timestep_s
        self.max_kpa = self.sim.max_pressure_kpa
        self._boundary = MethodB()

        self.action_space = spaces.Box(-1.0, 1.0, shape=(4,), dtype=np.float32)
        obs = {
            "target": spaces.Box(-1.2, 1.2, shape=(9,), dtype=np.float32),
            "pressure": spaces.Box(0.0, 1.0, shape=(4,), dtype=np.float32),
        }
        w, h = self.finger_config.embedded_camera.cnn_input_px
        if obs_mode == "state":
            obs["markers"] = spaces.Box(-1.2, 1.2, shape=(9,), dtype=np.float32)
        elif obs_mode == "image":
            obs["image"] = spaces.Box(0, 255, shape=(h, w, 3), dtype=np.uint8)
        elif obs_mode == "boundary":
            obs["boundary"] = spaces.Box(0, 255, shape=(h, w, 1), dtype=np.uint8)
        self.observation_space = spaces.Dict(obs)

        self.target: Target | None = None
        self._prev_action = np.zeros(4)
        self._viewer: Any = None

    # ------------------------------------------------------------------ task hooks
    def _reset_target(self, options: Mapping[str, Any]) -> Target:
        raise NotImplementedError

    def _advance_target(self) -> Target:
        assert self.target is not None
        return self.target

    # ------------------------------------------------------------------ gymnasium API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self.sim.reset(seed=int(self.np_random.integers(2**31)))
        self.sim.apply_tip_force([0.0, 0.0, 0.0])
        self._prev_action = -np.ones(4)  # zero pressure
        self.target = self._reset_target(options or {})
        gt = self.sim.ground_truth(BACKBONE_STATIONS)
        return self._observation(gt), self._info(gt, self._errors(gt), {})

    def step(self, action: np.ndarray):
        if self.target is None:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (4,) or not np.all(np.isfinite(a)):
            raise ValueError(f"action must be 4 finite numbers in [-1, 1] (up, down, left, right), got {action!r}")
        a = np.clip(a, -1.0, 1.0)
        self.sim.set_pressure_command((a + 1.0) * 0.5 * self.max_kpa)
        self._apply_push()
        self.sim.step(self.frame_skip)
        self.target = self._advance_target()
        gt = self.sim.ground_truth(BACKBONE_STATIONS)
        errors = self._errors(gt)
        terms = self._reward_terms(errors, a)
        self._prev_action = a
        reward = float(sum(terms.values()))
        info = self._info(gt, errors, terms)
        diverged = self.sim.has_diverged()
        info["physics_diverged"] = diverged
        terminated = bool(diverged or (self.terminate_on_success and info["is_success"]))
        if self.render_mode == "human":
            self.render()
        return self._observation(gt), reward, terminated, False, info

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
        obs = {
            "target": (self.target.markers_mm.reshape(-1) / MARKER_SCALE_MM).astype(np.float32),
            "pressure": np.clip(gt.pressure_kpa / self.max_kpa, 0.0, 1.0).astype(np.float32),
        }
        if self.obs_mode == "state":
            m = gt.markers_mm
            obs["markers"] = ((m[1:] - m[0]).reshape(-1) / MARKER_SCALE_MM).astype(np.float32)
        elif self.obs_mode == "image":
            obs["image"] = self.sim.render_embedded_cnn()
        elif self.obs_mode == "boundary":
            obs["boundary"] = (self._boundary.boundary(self.sim.render_embedded_cnn()) * 255)[..., None]
        return obs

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
        }

    # ------------------------------------------------------------------ rendering
    def render_embedded(self) -> np.ndarray:
        """The current 640x480 embedded-camera image (uint8 RGB), in every observation mode."""
        return self.sim.render_embedded()

    def render(self) -> np.ndarray | None:
        if self.render_mode == "rgb_array":
            return self._composite_frame()
        if self.render_mode == "human":
            return self._render_human()
        return None

    def _composite_frame(self) -> np.ndarray:
        """Outside view with the target (orange) and true (cyan) Bezier curves, embedded view inset."""
        assert self.target is not None
        w, h = self.render_size
        target_pts = np.concatenate([np.zeros((1, 3)), self.target.markers_mm])
        frame = self.sim.render_overview(w, h, curves=[
            (bezier_curve(target_pts, 24), (1.0, 0.55, 0.0, 1.0), 0.0012),
            (bezier_curve(self.sim.markers_mm(), 24), (0.0, 0.9, 1.0, 1.0), 0.0009),
        ])
        # At native size: the off-screen buffer (640x480) never leaves room to enlarge it.
        inset = self.sim.render_embedded_cnn()
        ih, iw = min(inset.shape[0], h), min(inset.shape[1], w)
        frame[:ih, :iw] = inset[:ih, :iw]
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

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_viewer"] = None
        return state
