"""Success against wall-clock time for each training choice measured: plot and JSON
from `softfinger train-agent` run folders (finished or stopped).

    python benchmarks/agent_choices.py --runs runs/agents/* --out benchmarks/results/agent_choices

Each run's eval.csv holds its held-out evaluations (20 seeds from 200,000) with the
training wall-clock seconds at each; the legend is the folder name.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from agents.sweep import plot_sweep, run_results
from perception.files import atomic_write_json


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", nargs="+", required=True, help="train-agent run folders")
    ap.add_argument("--out", required=True, help="path without suffix: writes .png and .json")
    ap.add_argument("--title", default="SAC on SoftFingerReach-v0: held-out evaluations against training time")
    args = ap.parse_args()
    results = run_results(args.runs)
    for r in results:
        cfg = json.loads((Path(r["out"]) / "run.json").read_text())
        r["config"] = {k: cfg.get(k) for k in ("env_kwargs", "env_wrapper", "hyperparams", "n_timesteps", "max_wall_s")}
    plot_sweep(results, f"{args.out}.png", args.title)
    atomic_write_json(f"{args.out}.json", results)
    for r in results:
        best = max(r["evals"], key=lambda e: (e["success_rate"], -e["marker_error_median_mm"]))
        print(f"{r['name']:60s} {r['timesteps']:7d} steps {r['wall_s'] / 60:5.1f} min: last "
              f"{r['evals'][-1]['success_rate']:.0%} / {r['evals'][-1]['marker_error_median_mm']:.2f} mm, best "
              f"{best['success_rate']:.0%} at {best['wall_s'] / 60:.1f} min")


if __name__ == "__main__":
    main()
