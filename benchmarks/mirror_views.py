"""How many mirror images to average: the marker error on the environments' rollouts of
a model reading each frame as it is, with one of its mirror images, and with all three
(the environments' `perception_mirror_average=True`), printed as JSON.

    python benchmarks/mirror_views.py --model loop-AP72k --episodes 10   # about 3 min here

The frames are `softfinger eval-perception --rollouts`'s (the same seed, nominal and
randomised). Each reading is mapped back to the frame's own pose (markers' x negated
for a left-right flip, y for an up-down flip; a pressure-reading model gets the
mirrored pressures), then averaged: mean marker error and tip p95, mm. One CPU thread.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

import softfinger_env  # noqa: F401  (headless GL before MuJoCo loads)
from agents.perception_eval import EVAL_SEED, forward_batches, rollout_frames
from perception.directions import mirror_pressure
from perception.inference import MIRRORS, BendingPerception

NAMES = {(False, False): "as is", (True, False): "left-right", (False, True): "up-down", (True, True): "both"}


def readings(model: BendingPerception, images: np.ndarray, pressure_kpa: np.ndarray | None) -> dict[str, np.ndarray]:
    """Markers (N, 3, 3) mm read from each mirror image of the frames, mapped back."""
    n = len(images)
    out = {}
    for h, v in MIRRORS:
        view = images[:, :, ::-1] if h else images
        view = np.ascontiguousarray(view[:, ::-1] if v else view)
        p = None if pressure_kpa is None else mirror_pressure(pressure_kpa, np.full(n, h), np.full(n, v))
        markers = forward_batches(model, view, p)[1].astype(np.float64)
        markers[..., 0] *= -1 if h else 1
        markers[..., 1] *= -1 if v else 1
        out[NAMES[(h, v)]] = markers
    return out


def summary(pred: np.ndarray, true: np.ndarray) -> dict[str, float]:
    err = np.linalg.norm(pred - true, axis=-1)
    return {"mean_mm": round(float(err.mean()), 3), "tip_p95_mm": round(float(np.percentile(err[:, 2], 95)), 3)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default="loop-AP72k")
    ap.add_argument("--episodes", type=int, default=10, help="episodes per rollout policy and condition")
    ap.add_argument("--seed", type=int, default=EVAL_SEED)
    args = ap.parse_args()
    torch.set_num_threads(1)
    model = BendingPerception.load(args.model)
    result: dict[str, object] = {"model": args.model, "episodes": args.episodes, "seed": args.seed}
    for name, randomize in (("nominal", False), ("randomised", True)):
        fr = rollout_frames(args.episodes, args.seed, randomize=randomize)
        r = readings(model, fr.images, fr.pressure_kpa if model.reads_pressure else None)
        combos = {"as is": [r["as is"]]}
        combos.update({f"as is + {k}": [r["as is"], r[k]] for k in ("left-right", "up-down", "both")})
        combos["all four"] = list(r.values())
        result[name] = {"frames": int(len(fr.images)),
                        **{k: summary(np.mean(v, axis=0), fr.markers_mm) for k, v in combos.items()}}
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
