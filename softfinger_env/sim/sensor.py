"""The realistic endoscope camera: what a small CMOS sensor and its USB pipeline do to
the rendered image (`SensorConfig`; sources of the values in the model README).

The renderer's 8-bit image, / 255, is taken as the light reaching each pixel in units
of the sensor's saturation at unity gain. `Sensor.apply(image, time_s)`:

1. vignetting: multiply by 1 - (1 - c) r^2 (r: distance from the centre, 1 at a corner;
   c = `corner_illumination`), the quadratic term of the cos^4 falloff;
2. auto-exposure: the analog gain g moves `ae_speed` of the way (in log) towards
   `ae_target` / mean(frame), within `gain_range`;
3. noise: electrons e = v * full_well (Poisson, approximated as Gaussian) plus read
   noise, amplified: DN = 255 g (e + n) / full_well, clipped and rounded to 8 bits;
4. auto white balance: grey-world gains (mean / channel mean), `awb_strength` of the
   way from 1, bounded to [1 / awb_max_gain, awb_max_gain], approached at
   `awb_speed` a frame, times a slow random drift (a bounded random walk);
5. MJPEG at `jpeg_quality`.

The speeds are per frame at 30 Hz and scale with the simulated time between frames.
The exposure and white-balance state advance once per simulated instant: rendering
the same instant twice (the CNN view and the full frame, say) uses the same gains
with fresh noise. `reset(rng)` starts them from unity with a new random stream.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from .config import SensorConfig

RATE_HZ = 30.0  # the frame rate the loop speeds are stated at (paper §2: 30 fps)


class Sensor:
    def __init__(self, config: SensorConfig) -> None:
        self.config = config
        self._rng = np.random.default_rng(0)
        self._vignette: dict[tuple[int, int], np.ndarray] = {}
        self.reset(None)

    def reset(self, rng: np.random.Generator | None) -> None:
        self._rng = rng if rng is not None else np.random.default_rng(0)
        self.gain = 1.0
        self.wb = np.ones(3)
        self.drift = np.ones(3)
        self._time: float | None = None

    def _vignetting(self, h: int, w: int) -> np.ndarray:
        key = (h, w)
        if key not in self._vignette:
            y, x = np.mgrid[0:h, 0:w].astype(np.float64)
            r2 = ((x - (w - 1) / 2) ** 2 + (y - (h - 1) / 2) ** 2) / (((w - 1) / 2) ** 2 + ((h - 1) / 2) ** 2)
            # / 255 folded in: the factor turns 8-bit values into vignetted light in one multiply
            self._vignette[key] = ((1.0 - (1.0 - self.config.corner_illumination) * r2) / 255.0)[..., None].astype(np.float32)
        return self._vignette[key]

    def _advance(self, light: np.ndarray, time_s: float) -> None:
        """Update exposure and white balance from this frame (once per instant)."""
        if self._time is not None and abs(time_s - self._time) < 1e-12:
            return
        c = self.config
        first = self._time is None
        # The speeds are per frame of a 30 Hz camera: frames further apart (a dataset keeping
        # every 4th) move the loops by the same amount per second of simulated time.
        frames = 1.0 if first else max((time_s - self._time) * RATE_HZ, 0.0)
        self._time = time_s
        mean = float(light.mean())
        lo, hi = c.gain_range
        want = min(max(c.ae_target / max(mean, 1e-6), lo), hi)
        speed = 1.0 if first else 1.0 - (1.0 - c.ae_speed) ** frames  # settled before its first frame
        self.gain = math.exp((1 - speed) * math.log(self.gain) + speed * math.log(want))
        channel = light.reshape(-1, 3).mean(axis=0)
        grey = np.clip(channel.mean() / np.maximum(channel, 1e-6), 1 / c.awb_max_gain, c.awb_max_gain) ** c.awb_strength
        aw = 1.0 if first else 1.0 - (1.0 - c.awb_speed) ** frames
        self.wb = np.exp((1 - aw) * np.log(self.wb) + aw * np.log(grey))
        step = self._rng.normal(0.0, c.wb_drift_std * np.sqrt(frames), 3)  # a random walk: std grows as sqrt(time)
        self.drift = np.clip(self.drift * np.exp(step), 1 / c.awb_max_gain, c.awb_max_gain)

    def apply(self, image: np.ndarray, time_s: float) -> np.ndarray:
        """The sensor's 8-bit RGB frame of a rendered (H, W, 3) uint8 image at `time_s`."""
        c = self.config
        h, w = image.shape[:2]
        light = image.astype(np.float32) * self._vignetting(h, w)
        self._advance(light, time_s)
        electrons = light * np.float32(c.full_well_e)
        noise = self._rng.standard_normal(light.shape, dtype=np.float32)
        noise *= np.sqrt(electrons + np.float32(c.read_noise_e ** 2))
        electrons += noise
        electrons *= np.float32(255.0 * self.gain / c.full_well_e)
        dn = np.round(np.clip(electrons, 0.0, 255.0))
        dn *= (self.wb * self.drift).astype(np.float32)  # white balance acts on the digitised values
        out = np.clip(np.round(dn), 0, 255).astype(np.uint8)
        if c.jpeg_quality > 0:
            ok, buf = cv2.imencode(".jpg", out[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, c.jpeg_quality])
            if not ok:
                raise RuntimeError("OpenCV could not JPEG-encode a frame")
            out = np.ascontiguousarray(cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1])
        return out
