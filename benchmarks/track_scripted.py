"""The benchmark's Track cells (circle and sweep, nominal finger, seeds 100,000+) for
every scripted controller: the open loop and the closed loops on true and perceived
markers, with and without damping, and 0.8.0's equal-weights loops on perceived markers.
`agents.benchmark.run_benchmark` with no Reach conditions: the same cells, code and
seeds as `softfinger benchmark`. A folder measured with other Track settings
(`LOOKAHEAD_STEPS`, `TRACK_LOOP`) is refused: give a new --out.

    python benchmarks/track_scripted.py --out runs/track-scripted      # 10 episodes a cell
"""

from __future__ import annotations

import argparse

from agents.benchmark import ControllerSpec, default_controllers, run_benchmark

import closed_loop_weighted  # noqa: E402  (benchmarks/ is the script's folder, on sys.path)


def controllers() -> list[ControllerSpec]:
    scripted = [s for s in default_controllers({}) if s.kind in ("open_loop", "closed_loop")]
    names = {s.name for s in scripted}
    return scripted + [s for s in closed_loop_weighted.controllers() if s.name not in names]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--episodes", type=int, default=10, help="Track episodes a cell")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    run_benchmark(args.out, episodes=10 * args.episodes, conditions=[], controllers=controllers(),
                  track_episodes=args.episodes, workers=args.workers)


if __name__ == "__main__":
    main()
