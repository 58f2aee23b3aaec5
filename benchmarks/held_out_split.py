"""Marker error of perception models on each dataset's held-out (test) split, or on a
sample of its training split, against the label markers the models were trained on
(JSON): a model trained on several datasets measured on each one's frames, and how much
better a model fits its own training frames than held-out ones.

    python benchmarks/held_out_split.py --weights loop-AP loop-AP48k \
        --data runs/reproduce-weights/data_loop runs/reproduce-weights/data_loop_s1 runs/reproduce-weights/data_loop_s2
    python benchmarks/held_out_split.py --weights loop-AP --data runs/reproduce-weights/data_loop --split train --max-frames 2400

The split is drawn frame by frame (`softfinger_env.datagen.collect`: each frame is a test
frame with probability test_fraction), so held-out frames share their sequences with
training frames: they measure fit to frames like the training ones, not to new motions
(for those, `softfinger eval-perception --rollouts`). Frames whose label markers were not
found (NaN) are left out, as in training. A model that reads the chamber pressures gets
each frame's recorded ones. One CPU thread.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from perception.dataset import load_dataset
from perception.inference import BendingPerception


def split_error(model: BendingPerception, root: str, split: str = "test", max_frames: int | None = None,
                seed: int = 0, batch: int = 256) -> dict[str, float]:
    ds = load_dataset(root)
    idx = np.flatnonzero(ds.split == split)
    if max_frames is not None and len(idx) > max_frames:
        idx = np.sort(np.random.default_rng(seed).choice(idx, max_frames, replace=False))
    errs = []
    for s in range(0, len(idx), batch):
        b = idx[s:s + batch]
        frames = np.stack([ds.load_image(i) for i in b])
        out = model.predict(frames, pressure_kpa=ds.pressure_kpa[b] if model.reads_pressure else None)
        errs.append(np.linalg.norm(out.markers_mm - ds.markers_label_mm[b], axis=-1))
    e = np.concatenate(errs) if errs else np.zeros((0, 3))
    e = e[np.all(np.isfinite(e), axis=1)]
    if len(e) == 0:
        raise ValueError(f"{root}: no {split} frames with label markers to measure")
    return {"n": int(len(e)), "mean_mm": float(e.mean()), "tip_mean_mm": float(e[:, 2].mean()),
            "p95_mm": float(np.percentile(e, 95))}


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--weights", nargs="+", required=True)
    ap.add_argument("--data", nargs="+", required=True)
    ap.add_argument("--split", choices=["test", "train"], default="test")
    ap.add_argument("--max-frames", type=int, default=None, help="a seeded sample of at most this many frames a dataset")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    result: dict[str, dict[str, dict[str, float]]] = {}
    for w in args.weights:
        model = BendingPerception.load(w)
        result[w] = {d: split_error(model, d, args.split, args.max_frames, args.seed) for d in args.data}
    print(json.dumps({"split": args.split, "max_frames": args.max_frames, "seed": args.seed, "results": result}, indent=1))
