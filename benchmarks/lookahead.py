"""Choose the scripted controllers' look-ahead on moving targets (agents.benchmark.
LOOKAHEAD_STEPS): RMS tip error on SoftFingerTrack-v0 circles and sweeps (nominal
finger) against the look-ahead in control steps, for the open loop and for the closed
loop at the benchmark's Track settings (TRACK_LOOP) on true and on perceived markers.
Selection seeds 300,000+ (the benchmark reports on 100,000+, training evaluates on
200,000+), so the choice is not made on the figures it is reported with.

    python benchmarks/lookahead.py --out benchmarks/results/lookahead.json      # about 15 min
"""

from __future__ import annotations

import argparse
import json

from agents.benchmark import TRACK_LOOP
from agents.evaluation import make_env, run_episodes, summarize
from agents.scripted import ClosedLoopController, OpenLoopController, SteadyStateTable
from perception.files import atomic_write_json

SELECTION_SEEDS_FROM = 300_000


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=float, nargs="+", default=[2.0, 2.25, 2.5, 2.75, 3.0])
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--table", default=None, help="steady-state table cache (.npz; built if missing)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    if args.episodes < 1 or any(not (k >= 0) for k in args.steps):
        ap.error(f"--episodes must be >= 1 and --steps >= 0, got {args.episodes} and {args.steps}")
    table = SteadyStateTable.cached(args.table)
    seeds = range(SELECTION_SEEDS_FROM, SELECTION_SEEDS_FROM + args.episodes)
    controllers = (
        ("open loop", "state", lambda k: OpenLoopController(table, lookahead_steps=k)),
        ("closed loop (true markers)", "state", lambda k: ClosedLoopController(table, lookahead_steps=k, **TRACK_LOOP)),
        ("closed loop (perceived)", "perception", lambda k: ClosedLoopController(table, lookahead_steps=k, **TRACK_LOOP)),
    )
    out: dict[str, dict[str, float]] = {}
    for name, obs_mode, make in controllers:
        out[name] = {}
        for traj in ("circle", "sweep"):
            env = make_env("SoftFingerTrack-v0", {"obs_mode": obs_mode, "trajectory": traj})
            try:
                for k in args.steps:
                    s = summarize(run_episodes(make(k), "SoftFingerTrack-v0", seeds=seeds, env=env))
                    out[name][f"{traj} lookahead={k:g}"] = round(s["tip_rms_mm"], 3)
                    print(f"{name}, {traj}, look-ahead {k:g} steps: RMS tip error {s['tip_rms_mm']:.3f} mm", flush=True)
            finally:
                env.close()
    result = {"seeds": f"{seeds.start}-{seeds.stop - 1}", "track_loop": TRACK_LOOP, "tip_rms_mm": out}
    if args.out:
        atomic_write_json(args.out, result)
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
