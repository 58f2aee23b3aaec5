"""Write simulated recordings the way a real rig makes them: an embedded-camera video, an
outer-camera video (the two label views side by side) and the outer camera's
calibration, for `perception.recordings.import_recording` and its tests."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from perception.dataset import row_markers
from perception.files import atomic_write_json

from ..sim.config import FingerConfig
from ..sim.mjcf import LABEL_VIEWS, label_calibration
from .collect import CollectConfig, simulate


def outer_calibration(finger: FingerConfig | None = None) -> dict:
    """The outer camera's calibration: the simulator's two label views side by side."""
    return label_calibration(finger)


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
        outer = np.concatenate([s.label_images[view] for view in LABEL_VIEWS], axis=1)  # as outer_calibration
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
    atomic_write_json(paths["calibration"], outer_calibration())
    atomic_write_json(paths["ground_truth"], {"markers_mm": truth})
    return paths
