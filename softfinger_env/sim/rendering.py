"""Off-screen rendering of the finger's cameras, and the light inside the chamber.

One GL context and one MuJoCo render context per simulation serve every camera at
any size up to the model's off-screen buffer; they are created on first use and
freed by `close()`. Frames are read into reused buffers and returned as fresh
arrays (callers may keep them).
"""

from __future__ import annotations

import math
import os
import threading
from dataclasses import dataclass

import mujoco
import numpy as np

from .config import LIGHTING_LEVELS, LightingConfig, LightingRandomization
from .gl import GL_PACKAGES_HINT, context_class, release_current
from .mjcf import GROUP_INNER, GROUP_MARKERS, GROUP_OUTER, GROUP_STAGE

# Endoscope LED (diffuse) and light reaching the lumen from outside through the
# silicone (ambient, 0-1 of full scale), per level of paper Fig. 10(a)/11. Reason,
# not measurement: "dark" leaves colours a few grey levels apart, so channel
# relations become unreliable (paper Fig. 11(d)); "bright" saturates the nearest
# wall, so pixel values of one region differ widely (paper §4.3).
LIGHTING_PRESETS: dict[str, tuple[float, float]] = {
    "dark": (0.10, 0.025),
    "a_bit_dark": (0.30, 0.14),
    "common": (0.55, 0.32),
    "bright": (1.10, 0.60),
}


def color_temperature_rgb(kelvin: float) -> np.ndarray:
    """RGB multiplier of a black-body light at `kelvin`, normalised to 1 at 6500 K.

    Tanner Helland's fit to the CIE 1964 black-body colours (good to a few per cent
    between 1000 and 40000 K), enough for a white-balance shift.
    """

    def raw(k: float) -> np.ndarray:
        t = k / 100.0
        r = 255.0 if t <= 66 else 329.698727446 * (t - 60) ** -0.1332047592
        g = 99.4708025861 * math.log(t) - 161.1195681661 if t <= 66 else 288.1221695283 * (t - 60) ** -0.0755148492
        b = 255.0 if t >= 66 else (0.0 if t <= 19 else 138.5177312231 * math.log(t - 10) - 305.0447927307)
        return np.clip(np.array([r, g, b]), 0.0, 255.0)

    return raw(kelvin) / raw(6500.0)


@dataclass(frozen=True)
class LightingState:
    """The light in effect for the embedded camera, resolved from a LightingConfig."""

    level: str
    led_scale: float
    ambient: float
    color_temperature_k: float
    noise_std: float

    @property
    def led_rgb(self) -> np.ndarray:
        return LIGHTING_PRESETS[self.level][0] * self.led_scale * color_temperature_rgb(self.color_temperature_k)

    @property
    def ambient_rgb(self) -> np.ndarray:
        base = LIGHTING_PRESETS[self.level][1] + self.ambient
        return base * color_temperature_rgb(self.color_temperature_k)

    @classmethod
    def resolve(cls, config: LightingConfig, rng: np.random.Generator | None) -> LightingState:
        """Fixed values of the config, or a draw from its randomisation ranges."""
        if config.level not in LIGHTING_LEVELS:
            raise ValueError(f"lighting level must be one of {LIGHTING_LEVELS}, got {config.level!r}")
        rnd: LightingRandomization | None = config.randomization
        if rnd is None or rng is None:
            return cls(config.level, 1.0, 0.0, config.color_temperature_k, config.noise_std)
        return cls(
            level=config.level,
            led_scale=float(rng.uniform(*rnd.led_scale)),
            ambient=float(rng.uniform(*rnd.ambient)),
            color_temperature_k=float(rng.uniform(*rnd.color_temperature_k)),
            noise_std=float(rng.uniform(*rnd.noise_std)),
        )


def scene_option(groups: tuple[int, ...]) -> mujoco.MjvOption:
    """An MjvOption that draws only the geoms and skins of `groups`."""
    opt = mujoco.MjvOption()
    opt.geomgroup[:] = 0
    opt.skingroup[:] = 0
    opt.sitegroup[:] = 0
    for g in groups:
        opt.geomgroup[g] = 1
        opt.skingroup[g] = 1
    return opt


EMBEDDED_GROUPS = (GROUP_INNER,)
LABEL_GROUPS = (GROUP_OUTER, GROUP_MARKERS)
# The overview shows the coloured chamber through the translucent wall, on the stage.
OVERVIEW_GROUPS = (GROUP_INNER, GROUP_OUTER, GROUP_MARKERS, GROUP_STAGE)


_contexts_made = 0
_forked_after_rendering = False


def _after_fork_in_child() -> None:
    global _forked_after_rendering
    _forked_after_rendering = _contexts_made > 0


os.register_at_fork(after_in_child=_after_fork_in_child)

FORKED_HINT = (
    "this process was forked from one that had already rendered, with llvmpipe's render threads on "
    "(LP_NUM_THREADS={threads!r}); a GL context made here would hang. Start workers with 'forkserver' or "
    "'spawn' (gymnasium AsyncVectorEnv(context='forkserver'), SB3 SubprocVecEnv(start_method='forkserver'); "
    "softfinger's make_perceived_vec does), or set LP_NUM_THREADS=0 before the first render"
)


class OffscreenRenderer:
    """Renders any fixed camera of a model into RGB uint8 arrays."""

    def __init__(self, model: mujoco.MjModel, max_geom: int = 200) -> None:
        global _contexts_made
        threads = os.environ.get("LP_NUM_THREADS")
        if _forked_after_rendering and threads != "0" and os.environ.get("MUJOCO_GL") in ("egl", "osmesa"):
            raise RuntimeError(FORKED_HINT.format(threads=threads))
        _contexts_made += 1
        self._model = model
        self._max_w = int(model.vis.global_.offwidth)
        self._max_h = int(model.vis.global_.offheight)
        try:
            self._gl = context_class()(self._max_w, self._max_h)
            self._gl.make_current()
        except Exception as exc:  # the GL libraries are missing or unusable
            raise RuntimeError(f"{GL_PACKAGES_HINT} (cause: {exc})") from exc
        try:
            self._ctx = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_100)
            mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._ctx)
        except BaseException:
            release_current(self._gl)
            self._gl.free()
            raise
        self.scene = mujoco.MjvScene(model, maxgeom=max_geom)
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._buffers: dict[tuple[int, int], np.ndarray] = {}
        self._closed = False
        # One thread at a time fills the scene and draws (`lock`: MuJoCo's GL context and
        # scene are not thread-safe), and each draw releases the context, so an env may be
        # stepped from another thread later. One env is still used by one thread at a time:
        # its physics is not thread-safe either.
        self.lock = threading.RLock()
        release_current(self._gl)

    def check_size(self, width: int, height: int) -> None:
        if not (isinstance(width, (int, np.integer)) and isinstance(height, (int, np.integer))):
            raise TypeError(f"image size must be integers, got width={width!r}, height={height!r}")
        if not (1 <= width <= self._max_w and 1 <= height <= self._max_h):
            raise ValueError(
                f"image size {width}x{height} must be between 1x1 and the off-screen buffer "
                f"{self._max_w}x{self._max_h}"
            )

    def update(self, data: mujoco.MjData, camera_id: int, option: mujoco.MjvOption) -> mujoco.MjvScene:
        """Fill the scene for `camera_id`; the caller may add geoms before `draw`."""
        if self._closed:
            raise RuntimeError("render called after close()")
        self._camera.fixedcamid = camera_id
        mujoco.mjv_updateScene(
            self._model, data, option, None, self._camera, mujoco.mjtCatBit.mjCAT_ALL, self.scene
        )
        return self.scene

    def draw(self, width: int, height: int) -> np.ndarray:
        """Rasterise the current scene at width x height; returns a new (H, W, 3) uint8 array."""
        self.check_size(width, height)
        with self.lock:
            if self._closed:
                raise RuntimeError("render called after close()")
            self._gl.make_current()
            try:
                rect = mujoco.MjrRect(0, 0, int(width), int(height))
                mujoco.mjr_render(rect, self.scene, self._ctx)
                buf = self._buffers.get((height, width))
                if buf is None:
                    buf = self._buffers[(height, width)] = np.empty((height, width, 3), dtype=np.uint8)
                mujoco.mjr_readPixels(buf, None, rect, self._ctx)
                return np.ascontiguousarray(buf[::-1])  # GL rows run bottom-up
            finally:
                release_current(self._gl)

    def render(
        self, data: mujoco.MjData, camera_id: int, option: mujoco.MjvOption, width: int, height: int
    ) -> np.ndarray:
        with self.lock:
            self.update(data, camera_id, option)
            return self.draw(width, height)

    def close(self) -> None:
        if self._closed:
            return
        with self.lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._gl.make_current()
                self._ctx.free()
            finally:
                self._gl.free()
