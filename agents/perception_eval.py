"""Evaluate bending perception on freshly simulated frames, against the simulator's ground truth."""

from __future__ import annotations

import statistics
import time
from dataclasses import replace
from typing import Any

import numpy as np
import torch

from perception.inference import BendingPerception
from perception.dataset import row_markers
from perception.directions import DIRECTIONS
from softfinger_env.datagen.collect import CollectConfig, simulate

# Fresh test sets use seeds far from the training dataset's (seed 0).
EVAL_SEED = 10_000


def evaluate(
    model: BendingPerception,
    n_samples: int = 600,
    seed: int = EVAL_SEED,
    lighting: str = "common",
    batch_size: int = 64,
    frames: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
) -> dict[str, Any]:
    """Direction accuracy and marker errors on `n_samples` new frames (the collection's
    mix of pure, diagonal and mixed bends). Direction accuracy counts the frames whose
    bend has a defined direction (see perception.directions.direction_class)."""
    images, directions, markers = frames if frames is not None else simulate_test_frames(n_samples, seed, lighting)
    probs, pred = [], []
    for s in range(0, len(images), batch_size):
        p, m = model.forward(model.preprocess(images[s : s + batch_size]))
        probs.append(p)
        pred.append(m)
    prob = np.concatenate(probs)
    est = np.concatenate(pred)
    err = np.linalg.norm(est - markers, axis=-1)  # (N, 3) mm
    has = directions >= 0
    correct = prob.argmax(1) == directions
    per_direction = {}
    for k, name in enumerate(DIRECTIONS):
        sel = directions == k
        per_direction[name] = {
            "n": int(sel.sum()),
            "accuracy": float(correct[sel].mean()) if sel.any() else None,
            "marker_error_mean_mm": float(err[sel].mean()) if sel.any() else None,
        }
    per_direction["none (rest or diagonal)"] = {
        "n": int((~has).sum()),
        "accuracy": None,
        "marker_error_mean_mm": float(err[~has].mean()) if (~has).any() else None,
    }
    return {
        "method": model.method,
        "n_frames": int(len(images)),
        "n_with_direction": int(has.sum()),
        "lighting": lighting,
        "seed": seed,
        "direction_accuracy": float(correct[has].mean()) if has.any() else None,
        "marker_error_mean_mm": float(err.mean()),
        "marker_error_p95_mm": float(np.percentile(err, 95)),
        "per_marker_mean_mm": {f"{s} mm": float(err[:, i].mean()) for i, s in enumerate((40, 70, 100))},
        "per_marker_p95_mm": {f"{s} mm": float(np.percentile(err[:, i], 95)) for i, s in enumerate((40, 70, 100))},
        "per_direction": per_direction,
    }


# Every 6th camera frame: 12 frames a bending process, so even a few hundred frames span
# the whole rotation of pure, diagonal and mixed processes (20 processes).
EVAL_FRAME_STRIDE = 6


def simulate_test_frames(
    n_samples: int, seed: int = EVAL_SEED, lighting: str = "common", frame_stride: int = EVAL_FRAME_STRIDE
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(images (N, 480, 640, 3), direction classes (N,), ground-truth markers (N, 3, 3) mm)."""
    cfg = replace(CollectConfig(), n_samples=n_samples, seed=seed, lighting=lighting, test_fraction=0.0,
                  frame_stride=frame_stride)
    images, dirs, markers = [], [], []
    for s in simulate(cfg):
        images.append(s.image)
        dirs.append(s.row["direction_index"])
        markers.append(row_markers(s.row, "gt"))
    return np.stack(images), np.array(dirs, dtype=np.int64), np.array(markers, dtype=np.float64)


def latency(model: BendingPerception, images: np.ndarray, repeats: int = 200, batch_size: int = 64) -> dict[str, float]:
    """Preprocessing + CNN per 640x480 frame on one thread (median), and batched throughput."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        times = []
        for i in range(repeats):
            frame = images[i % len(images)][None]
            t0 = time.perf_counter()
            model.forward(model.preprocess(frame))
            times.append(time.perf_counter() - t0)
        pre = []
        for i in range(min(repeats, 100)):
            t0 = time.perf_counter()
            model.preprocess(images[i % len(images)][None])
            pre.append(time.perf_counter() - t0)
    finally:
        torch.set_num_threads(threads)
    batch = images[:batch_size]
    model.forward(model.preprocess(batch))
    t0 = time.perf_counter()
    for _ in range(3):
        model.forward(model.preprocess(batch))
    per_frame_batched = (time.perf_counter() - t0) / (3 * len(batch))
    return {
        "one_thread_ms_per_frame_median": 1e3 * statistics.median(times),
        "one_thread_preprocess_ms_median": 1e3 * statistics.median(pre),
        "batched_frames_per_s": 1.0 / per_frame_batched,
        "batch_size": len(batch),
        "batched_threads": threads,
    }
