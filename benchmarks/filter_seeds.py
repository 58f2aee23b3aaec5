"""How much the marker filter's figures move from one fit to the next, and what an
average of several fits gives. Prints JSON.

    python benchmarks/filter_seeds.py --run RUN [--seeds 0 1 2 3] [--threads 1] [--episodes 10] [--out FILE]

`RUN` is a `softfinger train-filter` folder; its configuration (filter.json, or
train-filter's defaults) says which episodes, network and epochs. One filter is fitted
on all its episodes per seed (`fit_filter`, the markers' network only) with torch on
`--threads` threads (the fit's float sums, so its result, depend on the thread count as
well as on the seed). Each, and the average of their corrections (an ensemble, the
CNN's markers plus the mean of the filters' corrections), is measured on
eval-perception's rollout episodes (`--episodes` a policy from seed 10,000, nominal and
randomised, every second step from step 1: the frames of every rollout figure):
mean, p95, tip mean and p95, and the worst heat-map cell.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

import softfinger_env  # noqa: F401  (first: headless GL before mujoco loads)
from agents.marker_filter import FIT_THREADS, EpisodeReader, FilterConfig, filter_report  # noqa: E402
from agents.perception_eval import EVAL_SEED, ROLLOUT_POLICIES, iter_episodes  # noqa: E402
from perception.temporal import Episode, MarkerFilter, fit_filter  # noqa: E402


class Ensemble:
    """Several filters of one CNN as one: the CNN's markers plus the mean of their corrections."""

    def __init__(self, filters: list[MarkerFilter]) -> None:
        self.filters = filters
        self.metadata = filters[0].metadata
        self.mirror_average = filters[0].mirror_average

    def stream(self, n: int = 1) -> "_EnsembleStream":
        return _EnsembleStream([f.stream(n) for f in self.filters])


class _EnsembleStream:
    def __init__(self, streams: list) -> None:
        self.streams = streams

    def step(self, markers_mm: np.ndarray, pressure_kpa: np.ndarray, active=None):
        return np.mean([s.step(markers_mm, pressure_kpa, active)[0] for s in self.streams], axis=0), None


def summary(rep: dict) -> dict:
    o = rep["overall"]
    return {"mean_mm": round(o["mean_mm"], 4), "p95_mm": round(o["p95_mm"], 4), "tip_mean_mm": round(o["tip_mean_mm"], 4),
            "tip_p95_mm": round(o["tip_p95_mm"], 4), "worst_cell_mm": round(rep["heatmap"]["worst_cell_mm"], 4)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True, type=Path, help="a train-filter folder (its episodes/)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3])
    ap.add_argument("--threads", type=int, default=FIT_THREADS,
                    help="torch threads for the fits (default: train-filter's, %(default)s)")
    ap.add_argument("--episodes", type=int, default=10, help="eval-perception episodes a policy (default: %(default)s)")
    ap.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    args = ap.parse_args()
    if args.threads < 1 or len(set(args.seeds)) != len(args.seeds):
        ap.error(f"--threads must be >= 1 and --seeds distinct, got {args.threads} and {args.seeds}")
    meta_path = args.run / "filter.json"
    cfg = FilterConfig(**json.loads(meta_path.read_text())["config"]) if meta_path.exists() else FilterConfig()
    base = json.loads((args.run / "episodes" / "base.json").read_text())
    eps = []
    for tag, n in (("randomised", cfg.episodes_randomised), ("nominal", cfg.episodes_nominal)):
        for policy in ROLLOUT_POLICIES:  # train_filter's order
            for i in range(n):
                with np.load(args.run / "episodes" / f"{tag}-{policy}-{i:04d}.npz") as z:
                    eps.append(Episode(z["cnn_markers_mm"], z["pressure_kpa"], z["true_markers_mm"]))
    torch.set_num_threads(args.threads)
    filters, fit_s = {}, {}
    for seed in args.seeds:
        t = time.perf_counter()
        filters[seed] = fit_filter(eps, {**base, "config": asdict(cfg)}, hidden=cfg.hidden, epochs=cfg.epochs, seed=seed)
        fit_s[seed] = round(time.perf_counter() - t, 1)
    out = {"run": str(args.run), "episodes": len(eps), "threads": args.threads, "fit_s": fit_s, "eval": {}}
    for randomize in (False, True):
        reader = EpisodeReader(filters[args.seeds[0]])
        for e in iter_episodes(args.episodes, EVAL_SEED, randomize):
            reader(e)
        cond = "randomised" if randomize else "nominal"
        res = {f"seed {s}": summary(filter_report(f, reader.episodes)["filtered"]) for s, f in filters.items()}
        both = filter_report(Ensemble(list(filters.values())), reader.episodes)
        res["ensemble"] = summary(both["filtered"])
        res["cnn alone"] = summary(both["cnn"])
        out["eval"][cond] = res
    text = json.dumps(out, indent=1)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
