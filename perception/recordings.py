"""Real recordings to datasets: two videos (or two frame folders) from the embedded and
the outer camera become a dataset in `perception.dataset`'s format, labelled by the
same marker extraction as simulated data (paper §4.1: "we record the bending process
forming as videos via embedded and outer cameras, which are later cut into images
frame-by-frame").

The outer camera's calibration is a JSON file in `perception.labels.LabelCalibration`'s
format (the simulator writes the same for its label views)::

    {"views": [{"name": "side", "x0_px": 0, "width_px": 640, "height_px": 480,
                "mm_per_px": 0.25, "axes": ["-y", "+z"], "centre_mm": [0, 50]},
               {"name": "front", "x0_px": 640, ...}],
     "reference_mm": [0, 0]}

Each view is a horizontal slice of the outer frame starting at column `x0_px`, an
orthographic (telecentric) view whose image right and down run along the base-frame
axes `axes`. With two views (x and y between them) markers are 3-D; with one view the
coordinate it cannot see is set to 0, the paper's planar assumption, and the dataset's
notes say so.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Iterator

import cv2
import numpy as np

from .dataset import DatasetError, finalize, make_row
from .files import write_png
from .directions import direction_class
from .labels import CalibrationError, LabelCalibration, MarkerExtractionError, extract_markers

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


def iter_frames(source: str | os.PathLike[str]) -> Iterator[np.ndarray]:
    """RGB uint8 frames of a video file, or of the images in a folder in name order."""
    src = Path(source)
    if src.is_dir():
        files = sorted(p for p in src.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not files:
            raise DatasetError(f"{src} holds no image files ({', '.join(IMAGE_SUFFIXES)})")
        for p in files:
            img = cv2.imread(str(p), cv2.IMREAD_COLOR)
            if img is None:
                raise DatasetError(f"cannot read image {p}")
            yield cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        return
    if not src.exists():
        raise DatasetError(f"{src}: no such video file or frame folder")
    cap = cv2.VideoCapture(str(src))
    if not cap.isOpened():
        raise DatasetError(f"{src}: OpenCV cannot open it as a video")
    try:
        while True:
            ok, frame = cap.read()
            if not ok:
                break
            yield cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)
    finally:
        cap.release()


def load_calibration(path: str | os.PathLike[str]) -> LabelCalibration:
    """The outer camera's calibration from a JSON file (format: `perception.labels.LabelCalibration`)."""
    p = Path(path)
    try:
        return LabelCalibration.from_dict(json.loads(p.read_text()))
    except (OSError, json.JSONDecodeError, CalibrationError) as exc:
        raise DatasetError(f"{p}: cannot read the calibration JSON ({exc})") from exc


def markers_from_outer_frame(outer_rgb: np.ndarray, calibration: LabelCalibration) -> np.ndarray:
    """Markers (3, 3) in mm relative to the reference dot from one outer-camera frame."""
    return extract_markers(calibration.split(outer_rgb), calibration)[1:]


def import_recording(
    embedded: str | os.PathLike[str],
    outer: str | os.PathLike[str],
    calibration: LabelCalibration | dict[str, Any],
    out_dir: str | os.PathLike[str],
    test_fraction: float = 0.1,
    seed: int = 0,
) -> Path:
    """Cut both recordings frame by frame into a dataset at `out_dir`."""
    from .dataset import load_dataset

    if not isinstance(calibration, LabelCalibration):
        calibration = LabelCalibration.from_dict(calibration)
    root = Path(out_dir)
    if (root / "dataset.json").exists():
        return Path(load_dataset(root).root)
    rng = np.random.default_rng(seed)
    rows = []
    failures = 0
    emb_iter, out_iter = iter_frames(embedded), iter_frames(outer)
    for i, (emb, out) in enumerate(zip(emb_iter, out_iter)):
        write_png(root / "images" / f"{i:06d}.png", emb)
        try:
            markers = markers_from_outer_frame(out, calibration)
        except MarkerExtractionError:
            markers = np.full((3, 3), np.nan)
            failures += 1
        d_idx = direction_class(markers[2]) if np.all(np.isfinite(markers[2])) else -1
        split = "test" if rng.random() < test_fraction else "train"
        rows.append(make_row(i, split, 0, i, d_idx, None, markers, None, "recorded"))
    # Both recordings must end together: a leftover frame means they do not belong together.
    leftover_emb = next(emb_iter, None) is not None
    leftover_out = next(out_iter, None) is not None
    if leftover_emb or leftover_out:
        longer = "embedded" if leftover_emb else "outer"
        raise DatasetError(f"the {longer} recording has more frames than the other ({len(rows)}); they must be cut from the same run")
    if not rows:
        raise DatasetError("the recordings hold no frames")
    notes = {"label_extraction_failures": failures, "views": [v.name for v in calibration.views]}
    if len(calibration.views) == 1:
        notes["planar"] = "one outer view: the coordinate it cannot see is set to 0"
    finalize(root, rows, {"collect_config": {"source": "recording", "embedded": str(embedded), "outer": str(outer)},
                          "finger_config": None, "calibration": calibration.to_dict(), "notes": notes})
    return root
