"""Where the scripted closed loop on perceived markers misses: per episode, the final
marker error, the last step's perception error, how far the target's tip lies from the finger's
axis and the CNN's predicted error of each marker, worst first.

    python benchmarks/closed_loop_misses.py --stiffness-scale 0.8 --episodes 50

0.16.0 (loop-AP72k, the README's Environments section): on a 20 % softer finger the
four misses of 50 sit at the largest bends (tip 68.8-72.5 mm from the axis against a
median of 67.7 mm for the hits), where the predicted tip error is 3.7-4.8 mm.

0.24.0 (loop-AP120k-bent, 200 episodes, benchmarks/results/perception_0.24): all 12
misses have the target's tip less than 40 mm above the base plane (the tip's distance
from the axis saturates near 72 mm there and no longer tells deep bends apart), where
37.5 % of the softer finger's targets lie and 4.1 % of the D5-D8 loop collections' frames;
the CNN reads their middle marker 2-4.5 mm and their tip 5-12 mm off.
"""

from __future__ import annotations

import argparse
import sys

import gymnasium as gym
import numpy as np

import softfinger_env  # noqa: F401
from agents.scripted import ClosedLoopController, SteadyStateTable
from perception.labels import MARKER_SCALE_MM

SEEDS_FROM = 100_000  # the benchmark's held-out Reach seeds
HEIGHT_BANDS_MM = ((-100.0, 30.0), (30.0, 40.0), (40.0, 60.0), (60.0, 101.0))  # the target tip's z


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--stiffness-scale", type=float, default=0.8)
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--seed-offset", type=int, default=0, help=f"start at Reach seed {SEEDS_FROM:,} + this")
    ap.add_argument("--show", type=int, default=10, help="print this many of the worst episodes")
    ap.add_argument("--out", default=None, help="also write every episode and the bands here (JSON)")
    args = ap.parse_args()
    if args.episodes < 1 or args.seed_offset < 0:
        ap.error(f"--episodes must be >= 1 and --seed-offset >= 0, got {args.episodes} and {args.seed_offset}")
    env = gym.make("SoftFingerReach-v0", stiffness_scale=args.stiffness_scale)
    ctrl = ClosedLoopController(SteadyStateTable.build())
    rows = []
    first = SEEDS_FROM + args.seed_offset
    for seed in range(first, first + args.episodes):
        obs, info = env.reset(seed=seed)
        ctrl.reset(obs)
        done = False
        while not done:
            obs, _, terminated, truncated, info = env.step(ctrl.act(obs))
            done = terminated or truncated
        tip = obs["target"].reshape(3, 3)[2] * MARKER_SCALE_MM
        per_marker = np.linalg.norm(np.asarray(info["markers_pred_mm"]) - np.asarray(info["markers_true_mm"]), axis=-1)
        rows.append({"seed": seed, "success": bool(info["is_success"]),
                     "final_error_mm": round(float(info["marker_error_mm"]), 2),
                     "final_perception_error_mm": round(float(info["perception_error_mm"]), 2),
                     "final_perception_error_per_marker_mm": per_marker.round(2).tolist(),
                     "target_tip_off_axis_mm": round(float(np.linalg.norm(tip[:2])), 1),
                     "target_tip_height_mm": round(float(tip[2]), 1),
                     "predicted_error_mm": (np.asarray(obs["uncertainty"]) * MARKER_SCALE_MM).round(2).tolist()})
    env.close()
    rows.sort(key=lambda r: -r["final_error_mm"])
    for r in rows[:args.show]:
        print(r)
    hits = [r["target_tip_off_axis_mm"] for r in rows if r["success"]]
    misses = [r["target_tip_off_axis_mm"] for r in rows if not r["success"]]
    print(f"success {len(hits)}/{len(rows)}; target tip off axis: hits median {np.median(hits):.1f} mm, misses {misses}")
    height = np.array([r["target_tip_height_mm"] for r in rows])
    success = np.array([r["success"] for r in rows])
    bands = {}
    for lo, hi in HEIGHT_BANDS_MM:
        sel = (height >= lo) & (height < hi)
        if sel.any():
            bands[f"{lo:g}-{hi:g}"] = {"episodes": int(sel.sum()), "success_rate": float(success[sel].mean())}
            print(f"target tip {lo:g}-{hi:g} mm above the base plane: {sel.sum()} episodes, success {success[sel].mean():.1%}")
    if args.out:
        from perception.files import atomic_write_json

        atomic_write_json(args.out, {"command": " ".join(["python", *sys.argv]), "stiffness_scale": args.stiffness_scale,
                                     "seeds_from": first, "episodes": args.episodes,
                                     "success_rate": float(success.mean()), "height_bands": bands, "episodes_worst_first": rows})


if __name__ == "__main__":
    main()
