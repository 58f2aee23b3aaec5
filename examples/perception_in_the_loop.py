"""Benchmark perception in the loop: the same controller on perceived and on true markers.

The scripted closed loop (`agents.scripted.ClosedLoopController`: the calibrated map
plus an integral on `obs["markers"]`) reaches held-out Reach targets once through the
sensor (`obs_mode="perception"`, the environments' default CNN unless `--weights` names
another) and once on ground truth
(`obs_mode="state"`), under each condition; the gap is what the sensor costs. Also the
sensor's own error along the episodes. Writes `perception_in_the_loop.json` to `--out`.

    python examples/perception_in_the_loop.py --episodes 50 --out runs/example-loop
    python examples/perception_in_the_loop.py --episodes 2 --conditions nominal dark --out runs/example-loop-tiny
"""

from __future__ import annotations

import argparse
from pathlib import Path

from agents.benchmark import scripted_controller
from agents.evaluation import CONDITIONS, held_out_seeds, run_episodes, summarize
from agents.scripted import SteadyStateTable
from perception.files import atomic_write_json
from softfinger_env.envs.perceived import DEFAULT_PERCEPTION_MODEL


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="runs/example-loop")
    parser.add_argument("--episodes", type=int, default=50, help="held-out Reach episodes per cell")
    parser.add_argument("--conditions", nargs="+", default=["nominal", "payload_20g", "dark", "randomized"],
                        choices=list(CONDITIONS))
    parser.add_argument("--weights", default=DEFAULT_PERCEPTION_MODEL,
                        help="the perception model (default: the environments' %(default)s, read as its metadata says)")
    args = parser.parse_args()

    out = Path(args.out)
    table = SteadyStateTable.cached(out / "steady_state_table.npz")  # ~10 s the first time
    ctrl = scripted_controller("closed_loop", table, "SoftFingerReach-v0")
    results: dict[str, dict[str, dict[str, float]]] = {}
    print(f"{'condition':>14} | perceived: success, median | true: success, median | sensor error mean")
    for condition in args.conditions:
        row = {}
        for obs_mode in ("perception", "state"):
            kwargs = {"obs_mode": obs_mode, **CONDITIONS[condition]}
            if obs_mode == "perception":
                kwargs["perception_model"] = args.weights
            row[obs_mode] = summarize(run_episodes(ctrl, "SoftFingerReach-v0", kwargs, seeds=held_out_seeds(args.episodes)))
        results[condition] = row
        p, t = row["perception"], row["state"]
        print(f"{condition:>14} | {p['success_rate']:>5.0%}, {p['marker_error_median_mm']:5.2f} mm | "
              f"{t['success_rate']:>5.0%}, {t['marker_error_median_mm']:5.2f} mm | {p['perception_error_mean_mm']:.2f} mm")
    print(f"wrote {atomic_write_json(out / 'perception_in_the_loop.json', {'weights': args.weights, 'episodes': args.episodes, 'results': results})}")


if __name__ == "__main__":
    main()
