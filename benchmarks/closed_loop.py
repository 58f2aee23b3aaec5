"""Closed loop through the sensor: Reach success of scripted controllers on ground-truth
and on perceived markers, nominal and with a softer finger.

    python benchmarks/closed_loop.py                       # 50 held-out seeds per cell, the envs' default model and loop-A
    python benchmarks/closed_loop.py --models loop-A runs/my-model --episodes 100
    python benchmarks/closed_loop.py --models loop-AP48k --mirror-average --trust-mm 0   # also each frame with its mirror images
    python benchmarks/closed_loop.py --models loop-AP120k-bent --mirror-average --default-only --stiffness 0.8 \
        --episodes 150 --seed-offset 50   # the default reading alone, on the 150 seeds after the first 50
    python benchmarks/closed_loop.py --models loop-AP120k-bent --mirror-average --default-only \
        --filter filter-AP120k-bent   # its markers through the marker filter over time (perception.temporal)

Controllers (agents/scripted.py): the steady-state lookup table alone (feedforward, no
feedback), the table plus an integral term on the observed markers (by default each
marker weighed by the CNN's predicted error; also with equal weights), and for models
that predict their own error the integral's step weighted by the tip's (`--trust-mm`). Observations:
`obs_mode="state"` (true markers) and `obs_mode="perception"` (the CNN's). Success is
`info["is_success"]` (mean marker error <= 2 mm) at the episode's last step. Prints
JSON: success rate, final error median and max, the perception error along the
trajectories (mean, p95) and env steps per second.
"""

from __future__ import annotations

import argparse
import json
import pickle
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

import softfinger_env  # noqa: F401
from agents.scripted import OpenLoopController, ClosedLoopController, SteadyStateTable
from softfinger_env.envs.perceived import DEFAULT_PERCEPTION_MODEL, Perceiver

SEEDS_FROM = 100_000  # held out: no other benchmark or test uses these Reach seeds


def run(env_kw: dict, ctrl, episodes: int, first_seed: int = SEEDS_FROM) -> dict:
    env = gym.make("SoftFingerReach-v0", **env_kw)
    success, final, perception = [], [], []
    t0 = time.perf_counter()
    steps = 0
    for seed in range(first_seed, first_seed + episodes):
        obs, info = env.reset(seed=seed)
        ctrl.reset(obs)
        done = False
        while not done:
            obs, _, terminated, truncated, info = env.step(ctrl.act(obs))
            steps += 1
            done = terminated or truncated
            if "perception_error_mm" in info:
                perception.append(info["perception_error_mm"])
        success.append(bool(info["is_success"]))
        final.append(info["marker_error_mm"])
    env.close()
    out = {"success_rate": float(np.mean(success)), "final_error_median_mm": float(np.median(final)),
           "final_error_max_mm": float(np.max(final)), "env_steps_per_s": round(steps / (time.perf_counter() - t0), 1)}
    if perception:
        out["perception_error_mean_mm"] = float(np.mean(perception))
        out["perception_error_p95_mm"] = float(np.percentile(perception, 95))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--models", nargs="+", default=[DEFAULT_PERCEPTION_MODEL, "loop-A"],
                    help=f"perception weights to put in the loop (default: the environments' default model and loop-A, "
                         f"{DEFAULT_PERCEPTION_MODEL} loop-A; loop-AP72k loop-A until 0.25.0). Each is read once; "
                         f"--mirror-average adds the mirror-averaged readings")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--stiffness", type=float, nargs="+", default=[1.0, 0.8])
    ap.add_argument("--trust-mm", type=float, default=1.0,
                    help="also run the integral weighted by the model's predicted error (0: off; models with an uncertainty head)")
    ap.add_argument("--table", default=None, help="cache file for the steady-state table (built if missing)")
    ap.add_argument("--mirror-average", action="store_true",
                    help="also put each model in the loop reading every frame with its mirror images (perception_mirror_average=True)")
    ap.add_argument("--seed-offset", type=int, default=0,
                    help=f"start at Reach seed {SEEDS_FROM:,} + this (more seeds past the first --episodes without rerunning them)")
    ap.add_argument("--filter", default=None, metavar="FILTER",
                    help="put every perceived reading through this marker filter (perception_filter: a shipped name, "
                         "filter.pt or train-filter folder; it must have been trained on the model, read that way)")
    ap.add_argument("--default-only", action="store_true",
                    help="of the perceived rows, only each model with the controller's default weights, read "
                         "mirror-averaged where --mirror-average, else once")
    args = ap.parse_args()
    if args.episodes < 1 or args.seed_offset < 0:
        ap.error(f"--episodes must be >= 1 and --seed-offset >= 0, got {args.episodes} and {args.seed_offset}")
    first = SEEDS_FROM + args.seed_offset
    if args.table and Path(args.table).exists():
        table = pickle.loads(Path(args.table).read_bytes())
    else:
        table = SteadyStateTable.build()
        if args.table:
            Path(args.table).write_bytes(pickle.dumps(table))
    results = {}
    for k in args.stiffness:
        cond = f"stiffness_scale={k}"
        results[cond] = {
            "lookup, true markers": run({"obs_mode": "state", "stiffness_scale": k}, OpenLoopController(table), args.episodes, first),
            "lookup + integral, true markers": run({"obs_mode": "state", "stiffness_scale": k},
                                                   ClosedLoopController(table), args.episodes, first),
        }
        for m in args.models:
            # Each frame read once here; --mirror-average adds the mirror-averaged rows.
            kw = {"obs_mode": "perception", "perception_model": m, "stiffness_scale": k, "perception_mirror_average": False,
                  "perception_filter": args.filter}
            if args.default_only:
                mirror = bool(args.mirror_average)
                name = (f"lookup + integral, perceived ({m}{', mirror-averaged' if mirror else ''}"
                        f"{f', filtered by {args.filter}' if args.filter else ''})")
                results[cond][name] = run({**kw, "perception_mirror_average": mirror}, ClosedLoopController(table), args.episodes, first)
                continue
            # The controller's default weighs each marker by the CNN's predicted error
            # (models with an uncertainty head); equal weights as the reference.
            results[cond][f"lookup + integral, perceived ({m})"] = run(kw, ClosedLoopController(table), args.episodes, first)
            results[cond][f"lookup + integral, equal marker weights, perceived ({m})"] = run(
                kw, ClosedLoopController(table, uncertainty_floor_mm=None), args.episodes, first)
            if args.trust_mm and Perceiver(m).has_uncertainty:
                results[cond][f"lookup + uncertainty-weighted integral (trust {args.trust_mm} mm), perceived ({m})"] = run(
                    kw, ClosedLoopController(table, trust_mm=args.trust_mm, uncertainty_floor_mm=None), args.episodes, first)
            if args.mirror_average:
                mkw = {**kw, "perception_mirror_average": True}
                results[cond][f"lookup + integral, perceived ({m}, mirror-averaged)"] = run(
                    mkw, ClosedLoopController(table), args.episodes, first)
                results[cond][f"lookup + integral, equal marker weights, perceived ({m}, mirror-averaged)"] = run(
                    mkw, ClosedLoopController(table, uncertainty_floor_mm=None), args.episodes, first)
        print(json.dumps({cond: results[cond]}), file=sys.stderr, flush=True)  # progress; stdout holds one JSON document
    print(json.dumps({"episodes": args.episodes, "seeds_from": first, "results": results}, indent=1))


if __name__ == "__main__":
    main()
