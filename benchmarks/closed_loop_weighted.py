"""The closed loop on perceived markers with and without its per-marker weighting, in
the benchmark's conditions and seeds (`agents.benchmark.run_benchmark`, Reach and Track):
the weighted loop (`ClosedLoopController`'s default, `uncertainty_floor_mm=0.25`) and
0.8.0's equal-weights loop, each with and without damping.

    python benchmarks/closed_loop_weighted.py --out runs/benchmark-weighted        # 100 episodes a cell
    python benchmarks/closed_loop_weighted.py --out runs/bw --episodes 5

Writes `benchmark.md`, `benchmark.json`, `success.png` and `track_*.png` into `--out`
(what `benchmarks/results/closed_loop_weighted.*` holds) and resumes from its cells.
"""

from __future__ import annotations

import argparse

from agents.benchmark import DAMPING, ControllerSpec, run_benchmark

PERCEIVED = {"obs_mode": "perception", "perception_model": "loop-A"}  # what its results were measured on (0.9.0)


def controllers() -> list[ControllerSpec]:
    equal = {"uncertainty_floor_mm": None}
    return [
        ControllerSpec("closed loop (perceived)", "closed_loop", PERCEIVED,
                       note="map + integral on the CNN's markers (loop-A), each weighed by its predicted error"),
        ControllerSpec("closed loop + damping (perceived)", "closed_loop", PERCEIVED,
                       note=f"the same plus damping {DAMPING}", controller_kwargs={"damping": DAMPING}),
        ControllerSpec("closed loop, equal weights (perceived)", "closed_loop", PERCEIVED,
                       note="map + integral on the CNN's markers (loop-A), the markers weighed equally (0.8.0's default)",
                       controller_kwargs=equal),
        ControllerSpec("closed loop + damping, equal weights (perceived)", "closed_loop", PERCEIVED,
                       note=f"the same with damping {DAMPING} (0.8.0's damped loop)",
                       controller_kwargs={**equal, "damping": DAMPING}),
    ]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    run_benchmark(args.out, episodes=args.episodes, controllers=controllers(), workers=args.workers)


if __name__ == "__main__":
    main()
