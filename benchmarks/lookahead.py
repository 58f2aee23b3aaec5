"""Choose the scripted controllers' look-ahead on moving targets: RMS tip error on
SoftFingerTrack-v0 circles (true markers, nominal finger) against the look-ahead in
control steps, on seeds 0-9 (the benchmark uses 100,000+), the closed loop at the
benchmark's Track settings (TRACK_LOOP).

    python benchmarks/lookahead.py --out benchmarks/results/lookahead.json
"""

from __future__ import annotations

import argparse
import json

from agents.benchmark import TRACK_LOOP
from agents.evaluation import run_episodes, summarize
from agents.scripted import ClosedLoopController, OpenLoopController, SteadyStateTable
from perception.files import atomic_write_json


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=float, nargs="+", default=[0, 1, 2, 3, 4, 5, 6])
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--table", default=None, help="steady-state table cache (.npz; built if missing)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    table = SteadyStateTable.cached(args.table)
    out: dict[str, dict[str, float]] = {}
    for name, make in (("open loop", lambda k: OpenLoopController(table, lookahead_steps=k)),
                       ("closed loop (true markers)", lambda k: ClosedLoopController(table, lookahead_steps=k, **TRACK_LOOP))):
        out[name] = {}
        for k in args.steps:
            for traj in ("circle", "sweep"):
                s = summarize(run_episodes(make(k), "SoftFingerTrack-v0", {"obs_mode": "state", "trajectory": traj},
                                           seeds=range(args.episodes)))
                out[name][f"{traj} lookahead={k:g}"] = round(s["tip_rms_mm"], 3)
                print(f"{name}, {traj}, look-ahead {k:g} steps: RMS tip error {s['tip_rms_mm']:.3f} mm", flush=True)
    if args.out:
        atomic_write_json(args.out, out)
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
