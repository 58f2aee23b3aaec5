"""How far the label camera's markers (the paper's labels) are from the simulator's truth.

    python benchmarks/label_noise.py --data D5 D6 D7 D8 [--out label_noise.json]

The datasets pooled: the frames the label images could not label, then each marker's
label error (mm, against `markers_gt_mm`) overall and by how far out in the square the
frame's net pressure lies (its measured chamber pressures: max(|x|, |y|) of x = (right -
left) / P_max, y = (down - up) / P_max, P_max its collection's maximum chamber pressure):
mean, p95, max and the share of frames with an error above 0.5, 1 and 5 mm. (Near full
bends in one plane the dots lie on a line the other view sees end-on, where they merge:
`perception.labels.fuse_orthogonal_views` then gives a hidden dot the covering dot's
coordinate.) Prints JSON.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from perception.dataset import load_dataset

BANDS = ((0.0, 0.5), (0.5, 0.75), (0.75, 0.875), (0.875, 1.0))


def _stats(err: np.ndarray) -> dict[str, object]:
    """err (N, 3) mm, finite rows only."""
    if len(err) == 0:
        return {"frames": 0}
    worst = err.max(axis=1)
    return {"frames": int(len(err)),
            "mean_mm": [round(float(v), 4) for v in err.mean(axis=0)],
            "p95_mm": [round(float(v), 4) for v in np.percentile(err, 95, axis=0)],
            "max_mm": [round(float(v), 2) for v in err.max(axis=0)],
            **{f"share_any_marker_above_{t}_mm": round(float((worst > t).mean()), 4) for t in (0.5, 1, 5)},
            "frames_any_marker_above_5_mm": int((worst > 5).sum())}


def label_noise(folders: list[str]) -> dict[str, object]:
    sets = [load_dataset(f) for f in folders]
    for f, d in zip(folders, sets):
        # A recording has no simulator truth and may lack the finger's pressures: nothing to compare.
        if not (np.isfinite(d.markers_gt_mm).any() and np.isfinite(d.pressure_kpa).all()
                and "max_pressure_kpa" in d.info.get("finger_config", {}).get("chambers", {})):
            raise ValueError(f"{f}: label_noise.py needs a simulated collection (ground-truth markers, measured "
                             f"pressures and the finger config's max_pressure_kpa in dataset.json)")
    # Each frame's pressures as a share of its own collection's maximum (dataset.json's finger config).
    share = np.concatenate([d.pressure_kpa / float(d.info["finger_config"]["chambers"]["max_pressure_kpa"]) for d in sets])
    out = label_error_stats(np.concatenate([d.markers_gt_mm for d in sets]), np.concatenate([d.markers_label_mm for d in sets]),
                            share)
    return {"datasets": [str(Path(f)) for f in folders], **out}


def label_error_stats(g: np.ndarray, lb: np.ndarray, share: np.ndarray) -> dict[str, object]:
    """Label error statistics of true markers `g` and labels `lb` (N, 3, 3) mm, with the
    measured chamber pressures `share` (N, 4: up, down, left, right) as shares of P_max."""
    err = np.linalg.norm(lb - g, axis=-1)
    ok = np.all(np.isfinite(err), axis=1)
    x = share[:, 3] - share[:, 2]
    y = share[:, 1] - share[:, 0]
    edge = np.maximum(np.abs(x), np.abs(y))
    bands = {}
    for lo, hi in BANDS:
        m = ok & (edge >= lo) & ((edge < hi) if hi < BANDS[-1][1] else np.ones_like(ok))
        bands[f"{lo}-{hi}"] = _stats(err[m])
    return {"frames": int(len(err)),
            "unlabelled_frames": int((~ok).sum()), "all": _stats(err[ok]),
            "by_net_pressure_max_abs": bands}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", nargs="+", required=True, help="dataset folders (pooled)")
    ap.add_argument("--out", default=None, help="also write the JSON here")
    args = ap.parse_args()
    out = json.dumps(label_noise(args.data), indent=1)
    print(out)
    if args.out:
        from perception.files import atomic_write_text

        atomic_write_text(Path(args.out), out + "\n")


if __name__ == "__main__":
    main()
