"""The benchmark's rows of the shipped SB3 policies alone (`agents/policies/*.zip`), every
condition, 100 Reach episodes a cell on the benchmark's seeds, Track circle and sweep:
`softfinger benchmark`'s trained rows without the scripted ones (resumes cell by cell
into --out). The same as `softfinger benchmark --controllers <the shipped names>`.

    python benchmarks/shipped_agents.py --out runs/benchmark-shipped --workers 2 [--only sac-reach-randomized]
"""

import argparse

from agents.benchmark import default_controllers, run_benchmark, select_controllers

if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True)
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--only", nargs="+", default=None, help="these shipped names (default: every shipped policy)")
    args = ap.parse_args()
    shipped = [s for s in default_controllers() if s.kind == "sb3"]
    try:
        specs = select_controllers(shipped, args.only)
    except ValueError as exc:
        ap.error(f"--only: {exc}")
    run_benchmark(args.out, episodes=args.episodes, controllers=specs, workers=args.workers)
