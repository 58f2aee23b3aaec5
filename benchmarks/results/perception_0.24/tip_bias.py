"""One-off check, kept beside its output (not a maintained benchmark): which way a model
misreads the tip at each bend, on `eval-perception --rollouts`' frames, mirror-averaged.

    python benchmarks/results/perception_0.24/tip_bias.py --models loop-AP120k-bent RUN [--randomize] --out FILE.json

Per band of the true tip's distance from the axis: the tip's mean and p95 error, and its
mean signed error in height above the base plane (negative: read lower, i.e. more
curled) and in distance from the axis (negative: read nearer the axis).
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from agents.perception_eval import forward_batches, rollout_frames
from perception.files import atomic_write_json
from perception.inference import BendingPerception

BANDS_MM = ((0, 40), (40, 55), (55, 65), (65, 70), (70, 80))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--models", nargs="+", required=True)
    ap.add_argument("--randomize", action="store_true")
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--seed", type=int, default=10_000)
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    frames = rollout_frames(args.episodes, args.seed, randomize=args.randomize)
    true = frames.markers_mm
    off = np.linalg.norm(true[:, 2, :2], axis=1)
    out: dict[str, object] = {"frames": int(len(true)), "randomize": args.randomize, "seed": args.seed, "models": {}}
    for name in args.models:
        model = BendingPerception.load(name)
        pred = forward_batches(model, frames.images, frames.pressure(slice(None), model), mirror_average=True)[1]
        err = np.linalg.norm(pred - true, axis=-1)
        bands = {}
        for lo, hi in BANDS_MM:
            sel = (off >= lo) & (off < hi)
            bands[f"{lo}-{hi}"] = {
                "frames": int(sel.sum()), "tip_mean_mm": round(float(err[sel, 2].mean()), 3),
                "tip_p95_mm": round(float(np.percentile(err[sel, 2], 95)), 3),
                "tip_height_bias_mm": round(float((pred[sel, 2, 2] - true[sel, 2, 2]).mean()), 3),
                "tip_off_axis_bias_mm": round(float((np.linalg.norm(pred[sel, 2, :2], axis=1) - off[sel]).mean()), 3)}
        out["models"][name] = {"mean_mm": round(float(err.mean()), 3),
                               "tip_p95_mm": round(float(np.percentile(err[:, 2], 95)), 3), "bands": bands}
        print(json.dumps({name: out["models"][name]}, indent=1))
    atomic_write_json(args.out, out)


if __name__ == "__main__":
    main()
