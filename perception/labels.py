"""Marker labels from label-camera images, the paper's way (paper §3.1, Fig. 2(a)-(d)).

Binarise the image so that only the marker dots remain, find the dots as connected
components, take their centroids, and normalise them to the fixed reference dot
(paper Eq. 1). Pure NumPy/OpenCV: it runs on a real outer camera's frames as well
as on simulated ones.

`extract_markers(images, calibration)` is the one entry point, used by simulated
collection and by real recordings alike. The outer camera is described by a
`LabelCalibration`: one or two orthographic views, each a horizontal slice of the
outer frame, mapping pixels to base-frame millimetres. Two orthogonal views (one at
the up/down bending plane, one at the left/right plane) give 3-D markers
(`fuse_orthogonal_views`); one view gives the two coordinates it sees and sets the
third to 0, the paper's planar assumption.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Any, Mapping

import cv2
import numpy as np

from .colour import as_rgb_image


# Paper Eq. 1's scale coefficient l: marker coordinates divided by the finger's length
# (100 mm) are the CNN's regression targets and the environments' observations.
MARKER_SCALE_MM = 100.0


class MarkerExtractionError(ValueError):
    """The dots in a label image could not be found or told apart."""


class CalibrationError(ValueError):
    """A label-camera calibration is malformed."""


@dataclass(frozen=True)
class DotDetector:
    """Binarisation of marker dots by channel relation, then connected components.

    A pixel belongs to a dot when its `channel` exceeds both other channels by
    `margin` grey levels: a channel relation rather than an absolute threshold, so
    it holds when the light changes (paper §4.3). The default finds green dots.
    """

    channel: int = 1  # 0 = R, 1 = G, 2 = B
    margin: int = 25
    min_area_px: int = 12
    max_area_px: int = 20000

    def __post_init__(self) -> None:
        if self.channel not in (0, 1, 2):
            raise ValueError(f"channel must be 0 (R), 1 (G) or 2 (B), got {self.channel!r}")
        if not (0 <= self.margin <= 255):
            raise ValueError(f"margin must be in [0, 255], got {self.margin!r}")

    def binarise(self, image_rgb: np.ndarray) -> np.ndarray:
        img = as_rgb_image(image_rgb)
        c = img[..., self.channel].astype(np.int16)
        others = [img[..., k].astype(np.int16) for k in range(3) if k != self.channel]
        mask = (c - others[0] > self.margin) & (c - others[1] > self.margin)
        return mask.astype(np.uint8)

    def find(self, image_rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Centroids (k, 2) as continuous (x = column, y = row) pixel coordinates, pixel
        centres at +0.5, and the dots' areas in pixels, largest first."""
        mask = self.binarise(image_rgb)
        n, _, stats, centroids = cv2.connectedComponentsWithStats(mask, connectivity=8)
        areas = stats[1:, cv2.CC_STAT_AREA]
        keep = (areas >= self.min_area_px) & (areas <= self.max_area_px)
        pts = centroids[1:][keep] + 0.5
        areas = areas[keep]
        order = np.argsort(-areas, kind="stable")
        return pts[order].astype(np.float64), areas[order].astype(np.int64)


def normalise_to_reference(points: np.ndarray, reference: np.ndarray, scale: np.ndarray | float) -> np.ndarray:
    """Paper Eq. 1: ((x - x_re) / l_x, (y - y_re) / l_y) for every point."""
    pts = np.asarray(points, dtype=np.float64)
    scale_arr = np.broadcast_to(np.asarray(scale, dtype=np.float64), pts.shape[-1:])
    if np.any(scale_arr == 0) or not np.all(np.isfinite(scale_arr)):
        raise ValueError(f"scale coefficients must be finite and non-zero, got {scale!r}")
    return (pts - np.asarray(reference, dtype=np.float64)) / scale_arr


def order_chain(points: np.ndarray, start: int) -> np.ndarray:
    """Order dots along the finger: from the reference dot, the path through all dots
    with the least total length (exhaustive for the few dots a finger carries)."""
    pts = np.asarray(points, dtype=np.float64)
    n = len(pts)
    rest = [i for i in range(n) if i != start]
    if n > 8:
        raise ValueError(f"order_chain orders at most 8 dots, got {n}")
    best, best_len = None, np.inf
    for perm in itertools.permutations(rest):
        path = (start, *perm)
        length = float(np.sum(np.linalg.norm(np.diff(pts[list(path)], axis=0), axis=1)))
        if length < best_len:
            best, best_len = path, length
    return np.asarray(best, dtype=np.int64)


@dataclass(frozen=True)
class OrthographicView:
    """Calibration of one orthographic label view: pixel -> base-frame millimetres.

    `axes` names the base-frame axis (with sign) that runs along image +x (right)
    and image +y (down); `centre_mm` is the base-frame position of the image centre
    along those two axes. `name` tells views apart and `x0_px` is the column where
    the view starts in an outer frame that holds several views side by side.
    """

    width_px: int
    height_px: int
    mm_per_px: float
    axes: tuple[str, str]  # e.g. ("-y", "+z")
    centre_mm: tuple[float, float]
    name: str = "view"
    x0_px: int = 0

    def to_mm(self, pixels: np.ndarray) -> np.ndarray:
        """(k, 2) continuous pixel coordinates -> (k, 2) signed base coordinates along `axes`' axes,
        i.e. the values of base axes (axes[0][1], axes[1][1])."""
        px = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
        out = np.empty_like(px)
        for k, (axis, size, centre) in enumerate(zip(self.axes, (self.width_px, self.height_px), self.centre_mm)):
            sign = -1.0 if axis[0] == "-" else 1.0
            out[:, k] = sign * ((px[:, k] - size / 2) * self.mm_per_px) + centre
        return out

    @property
    def axis_names(self) -> tuple[str, str]:
        return self.axes[0][1], self.axes[1][1]


def dots_in_view(
    image_rgb: np.ndarray,
    view: OrthographicView,
    reference_mm: tuple[float, float],
    n_dots: int = 4,
    detector: DotDetector | None = None,
) -> np.ndarray:
    """Base-frame coordinates (k, 2) of the dots found in one view, the reference first,
    then along the finger as far as the view can tell. k may be < n_dots where dots overlap."""
    det = detector or DotDetector()
    pts_px, _ = det.find(image_rgb)
    if len(pts_px) == 0:
        raise MarkerExtractionError("no marker dot found in the label image")
    pts = view.to_mm(pts_px)[:n_dots]
    ref = int(np.argmin(np.linalg.norm(pts - np.asarray(reference_mm), axis=1)))
    return pts[order_chain(pts, ref)]


def fuse_orthogonal_views(
    side: np.ndarray, side_axes: tuple[str, str], front: np.ndarray, front_axes: tuple[str, str], n_dots: int = 4
) -> np.ndarray:
    """3-D dot positions (n_dots, 3) in (x, y, z) from two views sharing the z axis.

    Each view gives two coordinates of its dots. The view whose dots spread furthest
    sideways sees the bend in its own plane, so its chain order is right; the other
    view's dots are matched to them by their shared z (a dot hidden behind another
    in that view then takes the covering dot's sideways coordinate, which is the
    same to within the overlap: near full bends in one plane it can be about 2 mm
    off; `benchmarks/label_noise.py` counts the label errors of a collection).
    """
    views = {"side": (np.asarray(side, float), side_axes), "front": (np.asarray(front, float), front_axes)}
    for name, (_, axes) in views.items():
        if axes[1] != "z" or axes[0] not in ("x", "y"):
            raise ValueError(f"{name} view must give (x or y, z) coordinates, got axes {axes!r}")
    if {side_axes[0], front_axes[0]} != {"x", "y"}:
        raise ValueError(f"the two views must give x and y between them, got {side_axes!r} and {front_axes!r}")
    complete = {k: v for k, v in views.items() if len(v[0]) == n_dots}
    if not complete:
        raise MarkerExtractionError(
            f"found {len(views['side'][0])} dots in the side view and {len(views['front'][0])} in the front "
            f"view; one view must show all {n_dots} separately"
        )
    primary = max(complete, key=lambda k: float(np.max(np.abs(complete[k][0][:, 0]))))
    other = "front" if primary == "side" else "side"
    p_pts, p_axes = views[primary]
    o_pts, o_axes = views[other]
    out = np.zeros((n_dots, 3))
    idx = {"x": 0, "y": 1}
    out[:, idx[p_axes[0]]] = p_pts[:, 0]
    if len(o_pts) == n_dots and np.all(np.abs(o_pts[:, 1] - p_pts[:, 1]) < 1.5):
        # Both chains agree on z: a one-to-one match.
        out[:, idx[o_axes[0]]] = o_pts[:, 0]
        out[:, 2] = 0.5 * (p_pts[:, 1] + o_pts[:, 1])
    else:
        nearest = np.argmin(np.abs(p_pts[:, 1][:, None] - o_pts[:, 1][None, :]), axis=1)
        out[:, idx[o_axes[0]]] = o_pts[nearest, 0]
        out[:, 2] = p_pts[:, 1]
    return out



VIEW_KEYS = ("name", "x0_px", "width_px", "height_px", "mm_per_px", "axes", "centre_mm")


@dataclass(frozen=True)
class LabelCalibration:
    """The outer (label) camera: one or two orthographic views and where the reference
    dot sits in them. JSON form (`to_dict`, `from_dict`)::

        {"views": [{"name": "side", "x0_px": 0, "width_px": 640, "height_px": 480,
                    "mm_per_px": 0.25, "axes": ["-y", "+z"], "centre_mm": [0, 50]},
                   {"name": "front", "x0_px": 640, ...}],
         "reference_mm": [0, 0]}
    """

    views: tuple[OrthographicView, ...]
    reference_mm: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        if not 1 <= len(self.views) <= 2:
            raise CalibrationError(f"a label calibration has one or two views, got {len(self.views)}")
        names = [v.name for v in self.views]
        if len(set(names)) != len(names):
            raise CalibrationError(f"label views need distinct names, got {names}")
        for v in self.views:
            if len(v.axes) != 2 or any(a[:1] not in "+-" or a[1:] not in ("x", "y", "z") for a in v.axes):
                raise CalibrationError(f"view {v.name!r}: axes must be two of +x, -x, +y, -y, +z, -z, got {v.axes!r}")
            if not (v.width_px > 0 and v.height_px > 0 and v.mm_per_px > 0 and v.x0_px >= 0):
                raise CalibrationError(f"view {v.name!r}: sizes and scale must be positive, got {v!r}")

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> LabelCalibration:
        views = d.get("views") if isinstance(d, Mapping) else None
        if not isinstance(views, list) or not 1 <= len(views) <= 2:
            raise CalibrationError(f"'views' must list one or two views, got {views!r}")
        out = []
        for v in views:
            missing = [k for k in VIEW_KEYS if k not in v]
            if missing:
                raise CalibrationError(f"view {v.get('name', '?')!r} lacks {', '.join(map(repr, missing))}")
            try:
                out.append(OrthographicView(
                    int(v["width_px"]), int(v["height_px"]), float(v["mm_per_px"]),
                    (str(v["axes"][0]), str(v["axes"][1])), (float(v["centre_mm"][0]), float(v["centre_mm"][1])),
                    name=str(v["name"]), x0_px=int(v["x0_px"]),
                ))
            except (TypeError, ValueError, IndexError) as exc:
                raise CalibrationError(f"view {v.get('name', '?')!r} has a malformed value: {exc}") from exc
        ref = d.get("reference_mm", (0.0, 0.0))
        return cls(tuple(out), (float(ref[0]), float(ref[1])))

    def to_dict(self) -> dict[str, Any]:
        return {
            "views": [
                {"name": v.name, "x0_px": v.x0_px, "width_px": v.width_px, "height_px": v.height_px,
                 "mm_per_px": v.mm_per_px, "axes": list(v.axes), "centre_mm": list(v.centre_mm)}
                for v in self.views
            ],
            "reference_mm": list(self.reference_mm),
        }

    def split(self, outer_rgb: np.ndarray) -> dict[str, np.ndarray]:
        """The views' images, cut from one outer-camera frame that holds them side by side."""
        img = as_rgb_image(outer_rgb)
        out = {}
        for v in self.views:
            if img.shape[0] < v.height_px or img.shape[1] < v.x0_px + v.width_px:
                raise MarkerExtractionError(
                    f"outer frame of {img.shape[1]}x{img.shape[0]} is too small for view {v.name!r} "
                    f"({v.width_px}x{v.height_px} at column {v.x0_px})"
                )
            out[v.name] = np.ascontiguousarray(img[: v.height_px, v.x0_px : v.x0_px + v.width_px])
        return out


def extract_markers(
    images: Mapping[str, np.ndarray],
    calibration: LabelCalibration | Mapping[str, Any],
    n_dots: int = 4,
    detector: DotDetector | None = None,
) -> np.ndarray:
    """Marker positions (n_dots, 3), mm, base frame, relative to the reference dot (Eq. 1
    with a scale of 1 mm; the first row is the reference, 0), from the label views'
    images ({view name: RGB image}) and their calibration."""
    cal = calibration if isinstance(calibration, LabelCalibration) else LabelCalibration.from_dict(calibration)
    found = []
    for view in cal.views:
        if view.name not in images:
            raise MarkerExtractionError(f"no image for label view {view.name!r}; got views {sorted(images)}")
        found.append((dots_in_view(images[view.name], view, cal.reference_mm, n_dots, detector), view.axis_names))
    if len(found) == 2:
        (a, a_axes), (b, b_axes) = found
        pts = fuse_orthogonal_views(a, a_axes, b, b_axes, n_dots)
    else:
        ((a, axes),) = found
        if len(a) != n_dots:
            raise MarkerExtractionError(f"found {len(a)} dots in the only view, expected {n_dots}")
        pts = np.zeros((n_dots, 3))
        index = {"x": 0, "y": 1, "z": 2}
        pts[:, index[axes[0]]] = a[:, 0]
        pts[:, index[axes[1]]] = a[:, 1]
    return normalise_to_reference(pts, pts[0], 1.0)
