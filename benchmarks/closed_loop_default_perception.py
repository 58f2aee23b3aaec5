"""The benchmark's scripted closed loops on perceived markers (with and without damping)
through the environments' default perception model, every condition, 100 Reach episodes
a cell on the benchmark's seeds, Track circle and sweep: `softfinger benchmark`'s
perceived rows alone (resumes cell by cell into --out). The same as `softfinger benchmark
--controllers 'closed loop (perceived)' 'closed loop + damping (perceived)'`.

    python benchmarks/closed_loop_default_perception.py --out runs/benchmark-default-perception --workers 2

0.12.0 (loop-AP): benchmarks/results/closed_loop_loop_ap_benchmark.{md,json}, about 10 min here.
"""

import argparse

from agents.benchmark import default_controllers, run_benchmark, select_controllers

PERCEIVED = ["closed loop (perceived)", "closed loop + damping (perceived)"]

if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True)
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    specs = select_controllers(default_controllers(), PERCEIVED)
    run_benchmark(args.out, episodes=args.episodes, controllers=specs, workers=args.workers)
