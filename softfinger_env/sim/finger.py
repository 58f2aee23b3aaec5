"""The simulated finger: physics, chambers, cameras and ground truth. No Gymnasium here.

    sim = FingerSim()                  # the paper's finger (FingerConfig defaults)
    sim.reset(seed=0)
    sim.set_pressure_command([60, 0, 0, 0])   # kPa: up, down, left, right
    sim.advance(1.0)                   # seconds of simulated time
    image = sim.render_embedded()      # 480x640x3 uint8, the endoscope's view
    gt = sim.ground_truth()            # markers, backbone, tip, bend, pressures

Positions are in the base frame, in millimetres (see `frames.py`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal, Sequence

import cv2
import mujoco
import numpy as np

from .config import CHAMBERS, FingerConfig, LightingConfig
from .derived import DerivedParameters, derive
from .frames import nearest_direction
from .mjcf import LABEL_VIEWS as _LABEL_VIEW_AXES, compile_scene, label_calibration
from .sensor import Sensor
from .rendering import EMBEDDED_GROUPS, LABEL_GROUPS, OVERVIEW_GROUPS, LightingState, OffscreenRenderer, scene_option

LabelView = Literal["side", "front"]
LABEL_VIEWS: tuple[str, ...] = tuple(_LABEL_VIEW_AXES)

# Holding a pressure for SETTLE_S brings the nominal finger to rest: > 7 periods of the
# first bending mode (0.2 s) and, with the valve's lag, > 30 of its time constants (50 ms).
SETTLE_S = 1.5
# A tip payload adds a slow, nearly neutral sideways mode (gravity's moment cancels part
# of the bending stiffness): with 20 g the shape still creeps by millimetres after
# SETTLE_S. `settle_to_rest` therefore holds on until the tip moves less than
# REST_TOLERANCE_MM within REST_WINDOW_S, for at most MAX_SETTLE_S.
REST_TOLERANCE_MM = 1e-3
REST_WINDOW_S = 0.25
MAX_SETTLE_S = 60.0


# Where the model stays stable (measured: full-pressure steps and settling to rest).
# A stiffness scale of 10 diverges within 60 steps of 33 ms; 0.05-5 stays stable.
STIFFNESS_SCALE_RANGE = (0.1, 5.0)
# 200 g on a finger of half the stiffness never comes to rest within 60 s (it hangs
# nearly neutrally); 100 g does at 0.5-1.0.
MAX_TIP_PAYLOAD_G = 100.0


class SettleError(RuntimeError):
    """The finger diverged or never came to rest under a held pressure."""


@dataclass(frozen=True)
class GroundTruth:
    """Exact state of the finger from the simulation, base frame, millimetres and radians."""

    time_s: float
    markers_mm: np.ndarray  # (4, 3): reference (base), then 40, 70, 100 mm
    backbone_mm: np.ndarray  # (n, 3) at evenly spaced arc lengths from base to tip
    tip_position_mm: np.ndarray  # (3,)
    tip_rotation: np.ndarray  # (3, 3): columns are the tip frame's axes in the base frame
    bend_angle_rad: float  # angle between the tip tangent and the base axis
    bend_direction_rad: float  # azimuth of the tip tangent, from +x (right) towards +y (down)
    direction: str  # nearest of up/down/left/right to the tip's displacement from rest, or "none"
    pressure_kpa: np.ndarray = field(repr=False)  # (4,) measured chamber pressures
    pressure_command_kpa: np.ndarray = field(repr=False)  # (4,)


class FingerSim:
    """A MuJoCo simulation of the vision-sensed soft finger."""

    def __init__(self, config: FingerConfig | None = None) -> None:
        self.config = config or FingerConfig()
        self.params: DerivedParameters = derive(self.config)
        self.model = compile_scene(self.config)
        self.data = mujoco.MjData(self.model)
        m = self.model
        g = self.config.geometry
        self._n_seg = g.n_segments
        self._seg_len_mm = g.segment_length_mm
        self._base_id = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "base")
        self._seg_ids = np.array(
            [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"seg{i}") for i in range(self._n_seg)]
        )
        self._marker_site_ids = np.array(
            [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, f"marker{k}") for k in range(4)]
        )
        self._tip_site_id = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tip")
        self._cam = {
            name: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, name)
            for name in ("embedded", "embedded_cnn", "label_side", "label_front", "overview")
        }
        self._light = {
            name: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_LIGHT, name)
            for name in ("led", "label_light_side", "label_light_front", "stage_key", "stage_fill")
        }
        self._k0 = m.jnt_stiffness.copy()
        self._c0 = m.dof_damping.copy()
        self._tip_mass0 = float(m.body_mass[self._seg_ids[-1]])
        self._tip_ipos0 = m.body_ipos[self._seg_ids[-1]].copy()
        self._tip_inertia0 = m.body_inertia[self._seg_ids[-1]].copy()
        self._payload_g = 0.0
        self._stiffness_scale = 1.0
        self._renderer: OffscreenRenderer | None = None
        self._opt_embedded = scene_option(EMBEDDED_GROUPS)
        self._opt_label = scene_option(LABEL_GROUPS)
        self._opt_overview = scene_option(OVERVIEW_GROUPS)
        self._rng = np.random.default_rng()
        self._noise_rng = np.random.default_rng()
        self.lighting = LightingState.resolve(self.config.lighting, None)
        cam = self.config.embedded_camera
        self.sensor = Sensor(cam.sensor) if cam.sensor.enabled else None
        mujoco.mj_forward(m, self.data)
        self._tip_rest_mm = self.tip_position_mm()

    # ------------------------------------------------------------------ lifecycle
    def reset(self, seed: int | None = None) -> None:
        """Back to rest (zero pressure, straight), time 0; reseed lighting randomisation and noise."""
        if seed is not None and not (isinstance(seed, (int, np.integer)) and seed >= 0):
            raise ValueError(f"seed must be a non-negative integer or None, got {seed!r}")
        self._rng = np.random.default_rng(seed)
        self._noise_rng = np.random.default_rng(self._rng.integers(2**63))
        mujoco.mj_resetData(self.model, self.data)
        self.data.xfrc_applied[:] = 0.0
        self.lighting = LightingState.resolve(self.config.lighting, self._rng)
        if self.sensor is not None:  # its own stream, derived from the seed: the light drawn is the ideal camera's
            self.sensor.reset(np.random.default_rng(None if seed is None else [int(seed), 1]))
        mujoco.mj_forward(self.model, self.data)

    def close(self) -> None:
        """Free the GL resources. Safe to call more than once."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __enter__(self) -> FingerSim:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __getstate__(self) -> dict[str, object]:
        # MuJoCo structs pickle; GL contexts do not and are recreated on demand.
        state = self.__dict__.copy()
        state["_renderer"] = None
        for key in ("_opt_embedded", "_opt_label", "_opt_overview"):
            state.pop(key)
        return state

    def __setstate__(self, state: dict[str, object]) -> None:
        self.__dict__.update(state)
        self._opt_embedded = scene_option(EMBEDDED_GROUPS)
        self._opt_label = scene_option(LABEL_GROUPS)
        self._opt_overview = scene_option(OVERVIEW_GROUPS)

    # ------------------------------------------------------------------ actuation
    @property
    def time_s(self) -> float:
        return float(self.data.time)

    @property
    def timestep_s(self) -> float:
        return float(self.model.opt.timestep)

    @property
    def max_pressure_kpa(self) -> float:
        return self.config.chambers.max_pressure_kpa

    def set_pressure_command(self, pressure_kpa: Sequence[float] | np.ndarray) -> None:
        """Command the four chamber pressures (kPa; up, down, left, right), each in [0, max]."""
        p = np.asarray(pressure_kpa, dtype=np.float64)
        if p.shape != (4,):
            raise ValueError(f"pressure command must have shape (4,) for chambers {CHAMBERS}, got {p.shape}")
        if not np.all(np.isfinite(p)):
            raise ValueError(f"pressure command must be finite, got {p.tolist()}")
        pmax = self.max_pressure_kpa
        if np.any(p < -1e-9) or np.any(p > pmax + 1e-9):
            raise ValueError(f"pressure command {p.tolist()} kPa must lie in [0, {pmax}] kPa for every chamber")
        self.data.ctrl[:] = np.clip(p, 0.0, pmax)

    def pressure_kpa(self) -> np.ndarray:
        """Measured chamber pressures (kPa), after the valves' first-order lag."""
        return self.data.act.copy()

    def pressure_command_kpa(self) -> np.ndarray:
        return self.data.ctrl.copy()

    def step(self, n_steps: int = 1) -> None:
        """Advance `n_steps` physics steps of `timestep_s`."""
        if not isinstance(n_steps, (int, np.integer)) or n_steps < 0:
            raise ValueError(f"n_steps must be a non-negative integer, got {n_steps!r}")
        if n_steps:
            mujoco.mj_step(self.model, self.data, nstep=int(n_steps))

    def advance(self, duration_s: float) -> None:
        """Advance by `duration_s` of simulated time (rounded to whole physics steps)."""
        if not (math.isfinite(duration_s) and duration_s >= 0):
            raise ValueError(f"duration_s must be finite and >= 0, got {duration_s!r}")
        self.step(int(round(duration_s / self.timestep_s)))

    def settle_at(self, pressure_kpa: Sequence[float] | np.ndarray, duration_s: float = SETTLE_S, reset_clock: bool = True) -> None:
        """Hold `pressure_kpa` with the valves already there (no lag) for `duration_s`
        (SETTLE_S brings the nominal finger to rest). The clock restarts at 0 unless
        `reset_clock` is False."""
        self.set_pressure_command(pressure_kpa)
        self.data.act[:] = self.data.ctrl
        self.advance(duration_s)
        if reset_clock:
            self.data.time = 0.0

    def settle_to_rest(self, pressure_kpa: Sequence[float] | np.ndarray, min_s: float = SETTLE_S) -> None:
        """`settle_at` for at least `min_s`, then on until the tip moves less than
        REST_TOLERANCE_MM in REST_WINDOW_S; the clock restarts at 0. Raises SettleError
        if the physics diverges or the finger still moves after MAX_SETTLE_S."""
        self.settle_at(pressure_kpa, min_s, reset_clock=False)
        tip = self.tip_position_mm()
        while True:
            where = (f"at {np.round(np.asarray(pressure_kpa, dtype=float), 2).tolist()} kPa "
                     f"(payload {self._payload_g} g, stiffness scale {self._stiffness_scale})")
            if self.has_diverged():
                raise SettleError(f"the finger diverged while settling {where}")
            if self.time_s >= MAX_SETTLE_S:
                raise SettleError(f"the finger still moves after {MAX_SETTLE_S} s {where}: no steady state")
            self.advance(REST_WINDOW_S)
            nxt = self.tip_position_mm()
            moved = float(np.linalg.norm(nxt - tip))
            tip = nxt
            if moved < REST_TOLERANCE_MM:
                break
        self.data.time = 0.0

    def has_diverged(self) -> bool:
        """True once MuJoCo reported instability or the state holds NaN/inf."""
        bad = self.data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number > 0
        return bool(bad or not np.all(np.isfinite(self.data.qpos)) or not np.all(np.isfinite(self.data.qvel)))

    def warnings(self) -> dict[str, int]:
        """MuJoCo warnings raised since reset, by name, omitting those that never occurred."""
        out = {}
        for name, value in mujoco.mjtWarning.__members__.items():
            if name != "mjNWARNING" and self.data.warning[int(value)].number:
                out[name] = int(self.data.warning[int(value)].number)
        return out

    # ------------------------------------------------------------------ disturbances
    def set_tip_payload(self, grams: float) -> None:
        """Hang a point mass of `grams` at the tip (0 removes it)."""
        if not (isinstance(grams, (int, float, np.integer, np.floating)) and math.isfinite(grams) and 0 <= grams <= MAX_TIP_PAYLOAD_G):
            raise ValueError(
                f"tip payload must be in [0, {MAX_TIP_PAYLOAD_G}] grams (beyond it the model has no steady state), got {grams!r}"
            )
        m, b = self.model, self._seg_ids[-1]
        m0, mp = self._tip_mass0, grams * 1e-3
        tip = np.array([0.0, 0.0, self._seg_len_mm * 1e-3])
        com = (m0 * self._tip_ipos0 + mp * tip) / (m0 + mp)
        # Parallel-axis shift of the segment's inertia and the point mass to the new COM.
        d0, dp = self._tip_ipos0 - com, tip - com
        extra = m0 * (d0 @ d0 - d0**2) + mp * (dp @ dp - dp**2)
        m.body_mass[b] = m0 + mp
        m.body_ipos[b] = com
        m.body_inertia[b] = self._tip_inertia0 + extra
        # Recompute derived constants (subtree masses) on scratch data, keeping the state.
        mujoco.mj_setConst(m, mujoco.MjData(m))
        self._payload_g = float(grams)

    @property
    def tip_payload_g(self) -> float:
        return self._payload_g

    def set_stiffness_scale(self, scale: float) -> None:
        """Scale the bending stiffness (and, Kelvin-Voigt, the damping) of the whole finger."""
        lo, hi = STIFFNESS_SCALE_RANGE
        if not (isinstance(scale, (int, float, np.integer, np.floating)) and math.isfinite(scale) and lo <= scale <= hi):
            raise ValueError(f"stiffness scale must be in [{lo}, {hi}] (outside it the simulation is unstable), got {scale!r}")
        self.model.jnt_stiffness[:] = self._k0 * scale
        self.model.dof_damping[:] = self._c0 * scale
        self._stiffness_scale = float(scale)

    @property
    def stiffness_scale(self) -> float:
        return self._stiffness_scale

    def apply_tip_force(self, force_n: Sequence[float] | np.ndarray) -> None:
        """Apply a constant force (N, base frame) at the tip until changed; zeros remove it."""
        f = np.asarray(force_n, dtype=np.float64)
        if f.shape != (3,) or not np.all(np.isfinite(f)):
            raise ValueError(f"tip force must be 3 finite numbers (N, base frame), got {force_n!r}")
        b = self._seg_ids[-1]
        f_world = self.data.xmat[self._base_id].reshape(3, 3) @ f
        tip_w = self.data.site_xpos[self._tip_site_id]
        com_w = self.data.xipos[b]
        self.data.xfrc_applied[b, :3] = f_world
        # xfrc_applied acts at the body's COM; add the moment that moves it to the tip.
        self.data.xfrc_applied[b, 3:] = np.cross(tip_w - com_w, f_world)

    def set_lighting(self, lighting: LightingConfig) -> None:
        """Change the light in the chamber now (randomised configs draw from the sim's RNG)."""
        self.lighting = LightingState.resolve(lighting, self._rng)

    # ------------------------------------------------------------------ ground truth
    def _to_base(self, points_world: np.ndarray) -> np.ndarray:
        o = self.data.xpos[self._base_id]
        r = self.data.xmat[self._base_id].reshape(3, 3)
        return (np.asarray(points_world) - o) @ r * 1e3

    def markers_mm(self) -> np.ndarray:
        """(4, 3) marker positions on the backbone: the fixed reference, then 40, 70, 100 mm."""
        return self._to_base(self.data.site_xpos[self._marker_site_ids])

    def backbone_at_mm(self, arclengths_mm: Sequence[float] | np.ndarray) -> np.ndarray:
        """Backbone points (n, 3) at the given arc lengths from the base (0 to the tip)."""
        s = np.asarray(arclengths_mm, dtype=np.float64).ravel()
        length = self.config.geometry.length_mm
        if np.any(s < 0) or np.any(s > length + 1e-9) or not np.all(np.isfinite(s)):
            raise ValueError(f"arc lengths must lie in [0, {length}] mm, got {s.tolist()}")
        i = np.minimum((s / self._seg_len_mm).astype(np.int64), self._n_seg - 1)
        local = s - i * self._seg_len_mm
        pos = self.data.xpos[self._seg_ids[i]]
        rot = self.data.xmat[self._seg_ids[i]].reshape(-1, 3, 3)
        world = pos + rot[:, :, 2] * (local * 1e-3)[:, None]
        return self._to_base(world)

    def backbone_mm(self, n_points: int = 20) -> np.ndarray:
        """Backbone points (n, 3) at `n_points` evenly spaced arc lengths, base to tip inclusive."""
        if not isinstance(n_points, (int, np.integer)) or n_points < 2:
            raise ValueError(f"n_points must be an integer >= 2, got {n_points!r}")
        return self.backbone_at_mm(np.linspace(0.0, self.config.geometry.length_mm, n_points))

    def tip_position_mm(self) -> np.ndarray:
        return self._to_base(self.data.site_xpos[self._tip_site_id][None])[0]

    def tip_rotation(self) -> np.ndarray:
        """Tip frame in the base frame (3x3); its third column is the tip tangent."""
        rb = self.data.xmat[self._base_id].reshape(3, 3)
        return rb.T @ self.data.xmat[self._seg_ids[-1]].reshape(3, 3)

    @staticmethod
    def _bend_angle(tangent: np.ndarray) -> float:
        return float(np.arccos(np.clip(tangent[2], -1.0, 1.0)))

    @staticmethod
    def _bend_azimuth(tangent: np.ndarray) -> float:
        if math.hypot(tangent[0], tangent[1]) < 1e-9:
            return 0.0
        return float(math.atan2(tangent[1], tangent[0]))

    def _direction(self, tip_mm: np.ndarray, min_displacement_mm: float) -> str:
        d = tip_mm - self._tip_rest_mm
        if math.hypot(d[0], d[1]) < min_displacement_mm:
            return "none"
        return CHAMBERS[nearest_direction(d)]

    def bend_angle_rad(self) -> float:
        """Angle between the tip tangent and the base axis."""
        return self._bend_angle(self.tip_rotation()[:, 2])

    def bend_direction_rad(self) -> float:
        """Azimuth of the tip tangent in the base x-y plane (0 = right, pi/2 = down); 0 when straight."""
        return self._bend_azimuth(self.tip_rotation()[:, 2])

    def direction(self, min_displacement_mm: float = 0.5) -> str:
        """Nearest of up/down/left/right to the tip's sideways displacement from its rest
        position; "none" while that displacement is below `min_displacement_mm`."""
        return self._direction(self.tip_position_mm(), min_displacement_mm)

    def ground_truth(self, n_backbone: int = 20) -> GroundTruth:
        # Called every env step: each quantity is computed once.
        tip = self.tip_position_mm()
        rotation = self.tip_rotation()
        return GroundTruth(
            time_s=self.time_s,
            markers_mm=self.markers_mm(),
            backbone_mm=self.backbone_mm(n_backbone),
            tip_position_mm=tip,
            tip_rotation=rotation,
            bend_angle_rad=self._bend_angle(rotation[:, 2]),
            bend_direction_rad=self._bend_azimuth(rotation[:, 2]),
            direction=self._direction(tip, 0.5),
            pressure_kpa=self.pressure_kpa(),
            pressure_command_kpa=self.pressure_command_kpa(),
        )

    # ------------------------------------------------------------------ cameras
    @property
    def renderer(self) -> OffscreenRenderer:
        if self._renderer is None:
            self._renderer = OffscreenRenderer(self.model)
        return self._renderer

    def _set_lights(self, camera: Literal["embedded", "label", "overview"]) -> None:
        """Each camera sees by its own lights: the LED inside, the label views' outside
        lights, the stage lights for the overview."""
        m, L = self.model, self._light
        m.light_active[L["led"]] = camera == "embedded"
        m.light_active[L["label_light_side"]] = m.light_active[L["label_light_front"]] = camera == "label"
        m.light_active[L["stage_key"]] = m.light_active[L["stage_fill"]] = camera == "overview"
        if camera == "embedded":
            m.light_diffuse[L["led"]] = self.lighting.led_rgb
            m.light_ambient[L["led"]] = self.lighting.ambient_rgb

    def _add_noise(self, image: np.ndarray) -> np.ndarray:
        std = self.lighting.noise_std
        if std <= 0:
            return image
        noise = self._noise_rng.normal(0.0, std, size=image.shape)
        return np.clip(image + noise, 0, 255).astype(np.uint8)

    def render_embedded(self, width: int | None = None, height: int | None = None) -> np.ndarray:
        """The endoscope's image (H, W, 3) uint8, 640x480 by default, with the current
        lighting and noise, through the realistic sensor if the config has one."""
        cam = self.config.embedded_camera
        w = cam.width_px if width is None else width
        h = cam.height_px if height is None else height
        self._set_lights("embedded")
        image = self.renderer.render(self.data, self._cam["embedded"], self._opt_embedded, w, h)
        if self.sensor is not None:  # extra noise (camera_noise_std, randomisation) comes on top of the sensor's
            return self._add_noise(self.sensor.apply(image, self.time_s))
        return self._add_noise(image)

    def render_embedded_cnn(self) -> np.ndarray:
        """The CNN's input view (115x224x3 by default): the paper's centred crop of the
        640x480 image, scaled, rendered directly at that size through a narrower lens.
        With a realistic sensor, the full frame goes through the sensor first and is then
        cropped and scaled, as a real frame would be."""
        cam = self.config.embedded_camera
        w, h = cam.cnn_input_px
        if self.sensor is not None:
            full = self.render_embedded()
            cw, ch = cam.crop_px
            y0, x0 = (cam.height_px - ch) // 2, (cam.width_px - cw) // 2
            return cv2.resize(full[y0:y0 + ch, x0:x0 + cw], (w, h), interpolation=cv2.INTER_AREA)
        self._set_lights("embedded")
        return self._add_noise(self.renderer.render(self.data, self._cam["embedded_cnn"], self._opt_embedded, w, h))

    def render_label(self, view: LabelView = "side") -> np.ndarray:
        """One outer label view (H, W, 3) uint8: the finger's translucent wall and its marker dots."""
        if view not in LABEL_VIEWS:
            raise ValueError(f"label view must be one of {LABEL_VIEWS}, got {view!r}")
        lab = self.config.label_camera
        self._set_lights("label")
        return self.renderer.render(self.data, self._cam[f"label_{view}"], self._opt_label, lab.width_px, lab.height_px)

    def render_labels(self) -> dict[str, np.ndarray]:
        """Both label views, {"side": image, "front": image}: the outer camera's frame."""
        return {view: self.render_label(view) for view in LABEL_VIEWS}

    def label_calibration(self) -> dict[str, object]:
        """The label views' calibration as data (pixel -> base-frame mm), in the JSON form
        of `perception.labels.LabelCalibration`, which finds the markers in the images:
        `extract_markers(sim.render_labels(), sim.label_calibration())`."""
        return label_calibration(self.config)

    def base_to_world(self, points_mm: np.ndarray) -> np.ndarray:
        """World positions (m) of base-frame points given in mm."""
        d, b = self.data, self._base_id
        return d.xpos[b] + (np.asarray(points_mm, dtype=np.float64) * 1e-3) @ d.xmat[b].reshape(3, 3).T

    def render_overview(
        self,
        width: int = 480,
        height: int = 480,
        curves: Sequence[tuple[np.ndarray, tuple[float, float, float, float], float]] = (),
    ) -> np.ndarray:
        """An outside view of the finger for humans: the coloured chamber through the
        translucent wall, the marker dots, on a stage with a 10 mm grid; with optional
        polylines drawn into the scene: (points (n, 3) in base-frame mm, rgba, width in m).
        (`overview_pixels` projects points for lines drawn over the image instead.)"""
        self._set_lights("overview")
        with self.renderer.lock:
            scene = self.renderer.update(self.data, self._cam["overview"], self._opt_overview)
            for points_mm, rgba, width_m in curves:
                pts = self.base_to_world(points_mm)
                colour = np.asarray(rgba, np.float32)
                for a, b in zip(pts[:-1], pts[1:]):
                    if scene.ngeom >= scene.maxgeom:
                        break
                    g = scene.geoms[scene.ngeom]
                    mujoco.mjv_initGeom(g, mujoco.mjtGeom.mjGEOM_CAPSULE, np.zeros(3), np.zeros(3), np.zeros(9), colour)
                    mujoco.mjv_connector(g, mujoco.mjtGeom.mjGEOM_CAPSULE, width_m, a, b)
                    scene.ngeom += 1
            return self.renderer.draw(width, height)

    def overview_pixels(self, points_mm: np.ndarray, width: int, height: int) -> np.ndarray:
        """Pixel coordinates (n, 2: column, row) in a `render_overview(width, height)` frame
        of base-frame points (n, 3) mm: the overview camera's pinhole projection."""
        cam = self._cam["overview"]
        d = self.data
        rel = self.base_to_world(np.atleast_2d(points_mm)) - d.cam_xpos[cam]
        local = rel @ d.cam_xmat[cam].reshape(3, 3)  # camera frame: x right, y up, looking along -z
        f = 0.5 * height / math.tan(math.radians(float(self.model.cam_fovy[cam])) / 2)
        depth = np.maximum(-local[:, 2], 1e-9)
        return np.stack([0.5 * width + f * local[:, 0] / depth, 0.5 * height - f * local[:, 1] / depth], axis=1)


__all__ = ["FingerSim", "GroundTruth", "LABEL_VIEWS", "MAX_TIP_PAYLOAD_G", "SETTLE_S", "STIFFNESS_SCALE_RANGE", "SettleError"]
