"""Accuracy of marker extraction from the label images (binarise, centroids, Eq. 1, two views),
against the simulator's ground truth, printed as JSON.

    python benchmarks/bench_labels.py [--n 200]

Poses: the collection's bending processes (pure, diagonal, mixed), every frame.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace

import numpy as np

import softfinger_env  # noqa: F401
from perception.dataset import row_markers  # noqa: E402
from softfinger_env.datagen.collect import CollectConfig, simulate  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--n", type=int, default=200)
    parser.add_argument("--seed", type=int, default=30_000)
    args = parser.parse_args()
    cfg = replace(CollectConfig(), n_samples=args.n, seed=args.seed, frame_stride=3)
    errs, failures = [], 0
    for s in simulate(cfg):
        gt, found = row_markers(s.row, "gt"), row_markers(s.row, "label")
        if not np.all(np.isfinite(found)):
            failures += 1
            continue
        errs.append(np.linalg.norm(found - gt, axis=1))
    e = np.array(errs)
    print(json.dumps({
        "frames": args.n,
        "extraction_failures": failures,
        "error_mean_mm": round(float(e.mean()), 4),
        "error_p95_mm": round(float(np.percentile(e, 95)), 4),
        "error_max_mm": round(float(e.max()), 4),
        "per_marker_max_mm": {f"{s} mm": round(float(e[:, i].max()), 4) for i, s in enumerate((40, 70, 100))},
    }, indent=2))


if __name__ == "__main__":
    main()
