"""Write simulated recordings the way a real rig makes them: an embedded-camera video, an
outer-camera video (the two label views side by side) and the outer camera's
calibration, for `perception.recordings.import_recording` and its tests."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from perception.dataset import atomic_write_text, row_markers

from .collect import CollectConfig, simulate
from .sim.config import FingerConfig


def outer_calibration(finger: FingerConfig | None = None) -> dict:
    lab = (finger or FingerConfig()).label_camera
    common = {"width_px": lab.width_px, "height_px": lab.height_px, "mm_per_px": lab.mm_per_px,
              "centre_mm": [0.0, lab.centre_arclength_mm]}
    return {
        "views": [
            {"name": "side", "x0_px": 0, "axes": ["-y", "+z"], **common},
            {"name": "front", "x0_px": lab.width_px, "axes": ["+x", "+z"], **common},
        ],
        "reference_mm": [0.0, 0.0],
    }


def write_recording(out_dir: str | Path, n_frames: int = 60, seed: int = 0, fourcc: str = "FFV1", suffix: str = ".avi") -> dict[str, Path]:
    """Simulate `n_frames` of the collection's bending processes and write the two videos.

    FFV1 is lossless, so frames come back bit for bit; lossy codecs (mp4v) shift colours.
    Returns the paths of embedded video, outer video, calibration and ground truth.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cfg = replace(CollectConfig(), n_samples=n_frames, seed=seed, save_label_images=True, test_fraction=0.0)
    paths = {"embedded": out / f"embedded{suffix}", "outer": out / f"outer{suffix}",
             "calibration": out / "calibration.json", "ground_truth": out / "ground_truth.json"}
    writers: dict[str, cv2.VideoWriter] = {}
    truth = []
    for s in simulate(cfg):
        outer = np.concatenate([s.label_images["side"], s.label_images["front"]], axis=1)
        for key, frame in (("embedded", s.image), ("outer", outer)):
            if key not in writers:
                writers[key] = cv2.VideoWriter(str(paths[key]), cv2.VideoWriter_fourcc(*fourcc), 30.0,
                                               (frame.shape[1], frame.shape[0]))
                if not writers[key].isOpened():
                    raise RuntimeError(f"OpenCV cannot write {paths[key]} with codec {fourcc!r}")
            writers[key].write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
        truth.append(row_markers(s.row, "gt").tolist())
    for w in writers.values():
        w.release()
    atomic_write_text(paths["calibration"], json.dumps(outer_calibration(), indent=2))
    atomic_write_text(paths["ground_truth"], json.dumps({"markers_mm": truth}))
    return paths
