"""Perception error against dataset size, on the states the environments visit.

    softfinger collect --mode loop --n-samples 24000 --out data/loop
    python benchmarks/loop_dataset_size.py --data data/loop --out runs/loop-size

Trains the CNN (method A by default, as the shipped loop-A; ground-truth labels) on the
first N training samples of a loop dataset for several N, with the same number of
gradient steps each (with the shipped recipe's light augmentation for A and the
uncertainty head), and measures each model on rollout frames of the environments (random steps, random
walks, feedforward reaches; nominal and randomised). Prints JSON and writes
`size_vs_error.png` and `size_vs_error.json` to `--out`. Each run resumes from its own
folder, so an interrupted study picks up where it stopped.
"""

from __future__ import annotations

import argparse
import dataclasses
import io
import json
import math
import time
from pathlib import Path

import numpy as np

import softfinger_env  # noqa: F401  (headless GL before anything renders)
from agents.perception_eval import evaluate_rollouts, rollout_frames
from perception.dataset import Dataset, load_dataset
from perception.files import atomic_write_bytes, atomic_write_json
from perception.inference import BendingPerception
from perception.train import TrainConfig, train


def _subset(ds: Dataset, n_train: int) -> Dataset:
    """The first `n_train` training samples and every test sample: the same runs as
    `train_subset` on the whole dataset, without preprocessing frames no run reads."""
    keep = np.flatnonzero(ds.split == "train")[:n_train]
    keep = np.sort(np.concatenate([keep, np.flatnonzero(ds.split == "test")]))
    return dataclasses.replace(
        ds, image_paths=[ds.image_paths[i] for i in keep], split=ds.split[keep], sequence=ds.sequence[keep],
        direction_index=ds.direction_index[keep], markers_gt_mm=ds.markers_gt_mm[keep],
        markers_label_mm=ds.markers_label_mm[keep], pressure_kpa=ds.pressure_kpa[keep], lighting=ds.lighting[keep])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True, help="a loop dataset (softfinger collect --mode loop)")
    ap.add_argument("--out", required=True, help="folder for the runs, the plot and the JSON")
    ap.add_argument("--sizes", type=int, nargs="+", default=[2000, 7000, 21600])
    ap.add_argument("--steps", type=int, default=5000, help="gradient steps per run (batch 32)")
    ap.add_argument("--method", choices=["A", "B"], default="A")
    ap.add_argument("--episodes", type=int, default=4, help="rollout episodes per policy and condition for evaluation")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=0, help="torch threads for training (0: torch's default)")
    args = ap.parse_args()

    out = Path(args.out)
    ds = load_dataset(args.data)
    n_train = int((ds.split == "train").sum())
    frames = {
        "nominal": rollout_frames(args.episodes, seed=40_000, randomize=False),
        "randomized": rollout_frames(args.episodes, seed=41_000, randomize=True),
    }
    rows = []
    for size in args.sizes:
        size = min(size, n_train)
        epochs = max(1, math.ceil(args.steps * 32 / size))
        cfg = TrainConfig(method=args.method, label_source="ground_truth", epochs=epochs, train_subset=size, seed=args.seed,
                          augment=args.method == "A", uncertainty=True, num_threads=args.threads)
        t0 = time.perf_counter()
        weights = train(_subset(ds, size), out / f"n{size}", cfg)
        model = BendingPerception.load(weights)
        row = {"train_samples": size, "epochs": epochs, "train_seconds": round(time.perf_counter() - t0, 1), "weights": str(weights)}
        for name, f in frames.items():
            r = evaluate_rollouts(model, f)
            row[name] = {k: r["overall"][k] for k in ("mean_mm", "p95_mm", "max_mm", "tip_p95_mm")}
            row[name]["worst_heatmap_cell_mm"] = r["heatmap"]["worst_cell_mm"]
        rows.append(row)
        print(json.dumps(row), flush=True)
    result = {"data": str(args.data), "method": args.method, "steps_per_run": args.steps, "runs": rows,
              "eval_frames": {k: int(len(v.images)) for k, v in frames.items()}}
    atomic_write_json(out / "size_vs_error.json", result)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    sizes = [r["train_samples"] for r in rows]
    for cond, style in (("nominal", "-o"), ("randomized", "--s")):
        ax.plot(sizes, [r[cond]["mean_mm"] for r in rows], style, label=f"{cond}: mean")
        ax.plot(sizes, [r[cond]["tip_p95_mm"] for r in rows], style, alpha=0.5, label=f"{cond}: tip p95")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("training samples (loop dataset)")
    ax.set_ylabel("marker error on rollouts (mm)")
    ax.set_title(f"method {args.method}, {args.steps} steps per run", fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120)
    plt.close(fig)
    atomic_write_bytes(out / "size_vs_error.png", buf.getvalue())
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
