"""How the closed loop's per-marker weighting was chosen: Reach success of
`ClosedLoopController` on perceived markers for each `uncertainty_floor_mm`, in every
benchmark condition, on seeds that neither the benchmark (100,000+) nor training's
held-out evaluations (200,000+) use.

    python benchmarks/marker_weights.py --out runs/marker-weights            # 30 seeds a cell, 2 workers
    python benchmarks/marker_weights.py --floors 0 0.25 --episodes 10 --out runs/mw

Floor 0 is the equal-weights loop. Prints a table (success % per condition and the sum
over conditions) and writes `marker_weights.json` into `--out`; finished cells are kept
in `--out/cells` and not run again.
"""

from __future__ import annotations

import argparse
import json
import math
import re
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

from agents.benchmark import ControllerSpec, run_cell
from agents.evaluation import CONDITIONS
from perception.files import atomic_write_json

SEEDS_FROM = 300_000  # selection seeds: held out from the benchmark's and training's


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--floors", type=float, nargs="+", default=[0.0, 0.1, 0.25, 0.5], help="mm; 0: equal weights")
    ap.add_argument("--model", default="loop-A")
    ap.add_argument("--episodes", type=int, default=30)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    if args.episodes < 1 or args.workers < 1 or any(not (math.isfinite(f) and f >= 0) for f in args.floors):
        raise SystemExit(f"--episodes and --workers must be >= 1 and --floors finite and >= 0, got {args.episodes}, "
                         f"{args.workers}, {args.floors}")
    from agents.scripted import SteadyStateTable

    out = Path(args.out)
    cells = out / "cells"
    cells.mkdir(parents=True, exist_ok=True)
    table = str(out / "table.npz")
    SteadyStateTable.cached(table)
    model_slug = re.sub(r"[^A-Za-z0-9.-]+", "_", args.model).strip("_")  # a path stays inside cells/
    floors = sorted({abs(f) for f in args.floors})

    def key(f: float, c: str) -> str:
        return f"{model_slug}_floor{f!r}_{c}_{args.episodes}"

    def job(f: float, c: str) -> dict:  # the benchmark's cell, on the selection seeds
        spec = ControllerSpec(f"floor {f:g}", "closed_loop", {"obs_mode": "perception", "perception_model": args.model},
                              controller_kwargs={"uncertainty_floor_mm": f or None})
        return {"spec": spec.__dict__, "table": table, "env_id": "SoftFingerReach-v0", "condition_kwargs": CONDITIONS[c],
                "episodes": args.episodes, "seed_from": SEEDS_FROM}

    jobs = {key(f, c): job(f, c) for f in floors for c in CONDITIONS}
    todo = {k: j for k, j in jobs.items() if not (cells / f"{k}.json").exists()}
    with ProcessPoolExecutor(args.workers) as pool:  # each cell saved as it finishes: a killed run resumes
        futures = {pool.submit(run_cell, j): k for k, j in todo.items()}
        for fut in as_completed(futures):
            atomic_write_json(cells / f"{futures[fut]}.json", fut.result()["summary"])
    results = {k: json.loads((cells / f"{k}.json").read_text()) for k in jobs}
    rows = {}
    print("| floor (mm) | " + " | ".join(CONDITIONS) + " | sum |")
    print("|---" * (len(CONDITIONS) + 2) + "|")
    for f in floors:
        succ = {c: round(100 * results[key(f, c)]["success_rate"]) for c in CONDITIONS}
        rows[f"{f:g}"] = {**succ, "sum": sum(succ.values())}
        print(f"| {f:g} | " + " | ".join(f"{v} %" for v in succ.values()) + f" | {sum(succ.values())} |")
    atomic_write_json(out / "marker_weights.json", {"model": args.model, "episodes": args.episodes, "seeds_from": SEEDS_FROM,
                                                     "success_percent": rows, "cells": results})


if __name__ == "__main__":
    main()
