"""What the outside view draws over the finger: the target, true and perceived bend
curves in three colours that stay apart on the stage's grey grid and on the chamber's
red, blue and yellow, and a legend naming them. The demo uses the same colours."""

from __future__ import annotations

from typing import Any, Sequence

import cv2
import numpy as np

from perception.curve import bezier_curve
from perception.labels import MARKER_SCALE_MM

# RGBA in [0, 1], for MuJoCo's geoms; `bgr255` turns one into an OpenCV colour.
TARGET_RGBA = (1.0, 0.5, 0.0, 1.0)  # orange
TRUE_RGBA = (0.0, 0.45, 1.0, 1.0)  # blue, lighter than the chamber's
PERCEIVED_RGBA = (0.9, 0.0, 0.8, 1.0)  # magenta
CURVE_POINTS = 24


def rgb255(rgba: Sequence[float]) -> tuple[int, int, int]:
    return tuple(int(round(255 * c)) for c in rgba[:3])  # type: ignore[return-value]


def outside_curves(env: Any) -> list[tuple[str, np.ndarray, tuple[float, ...], int]]:
    """(label, Bezier curve (n, 3) base-frame mm, rgba, line width px) for the target, the
    true and (perceived observation) the perceived bend of a reset `SoftFingerEnv`, in
    drawing order: the perceived line is thinner than the true one, so that where the
    sensor is right it runs inside it."""
    base = env.sim.markers_mm()[0]
    target = np.concatenate([base[None], base + env.target.markers_mm])
    curves = [("target", bezier_curve(target, CURVE_POINTS), TARGET_RGBA, 3),
              ("true", bezier_curve(env.sim.markers_mm(), CURVE_POINTS), TRUE_RGBA, 5)]
    if env.obs_mode == "perception" and "markers" in env._last_obs:
        pred = np.asarray(env._last_obs["markers"], np.float64).reshape(3, 3) * MARKER_SCALE_MM
        curves.append(("perceived", bezier_curve(np.concatenate([base[None], base + pred]), CURVE_POINTS),
                       PERCEIVED_RGBA, 2))
    return curves


def draw_polyline(frame: np.ndarray, pixels: np.ndarray, rgba: Sequence[float], width_px: int) -> np.ndarray:
    """An anti-aliased line through `pixels` (n, 2), with a white outline so that it
    reads over any colour of the chamber; drawn over everything (curves inside the
    translucent finger stay visible). In place; returns `frame`."""
    pts = np.round(np.asarray(pixels) * 16).astype(np.int32).reshape(-1, 1, 2)  # 4 fractional bits
    cv2.polylines(frame, [pts], False, (255, 255, 255), width_px + 2, cv2.LINE_AA, shift=4)
    cv2.polylines(frame, [pts], False, rgb255(rgba), width_px, cv2.LINE_AA, shift=4)
    return frame


def draw_legend(frame: np.ndarray, items: Sequence[tuple[str, Sequence[float] | None]], scale: float = 0.5) -> np.ndarray:
    """A legend box in the top right corner of `frame` (RGB, drawn in place): a colour
    swatch and a label per item (no swatch for a None colour)."""
    font, thick = cv2.FONT_HERSHEY_SIMPLEX, 1
    line_h = int(24 * scale / 0.5)
    widths = [cv2.getTextSize(label, font, scale, thick)[0][0] for label, _ in items]
    box_w = max(widths) + 44
    box_h = line_h * len(items) + 8
    x0, y0 = frame.shape[1] - box_w - 8, 8
    sub = frame[y0:y0 + box_h, x0:x0 + box_w]
    sub[:] = (0.25 * sub + 0.75 * 255).astype(np.uint8)  # a light, translucent panel
    cv2.rectangle(frame, (x0, y0), (x0 + box_w - 1, y0 + box_h - 1), (120, 120, 120), 1)
    for k, (label, rgba) in enumerate(items):
        y = y0 + 4 + line_h * k + line_h // 2
        if rgba is not None:
            cv2.line(frame, (x0 + 8, y), (x0 + 32, y), rgb255(rgba), 4, cv2.LINE_AA)
        cv2.putText(frame, label, (x0 + 38, y + int(6 * scale / 0.5)), font, scale, (30, 30, 30), thick, cv2.LINE_AA)
    return frame
