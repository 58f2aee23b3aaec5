"""Past the paper at the paper's scale: perception that holds in every light level with
the realistic endoscope camera (issue target: mean marker error <= 0.5 mm and direction
accuracy >= 99 % in dark, a_bit_dark, common and bright).

Collects the report's every-level training set at full size (2,200 samples, lighting
drawn around each level in turn, `SensorConfig.realistic()`) and a fresh test set per
level, trains the report's two past-the-paper models with the recipe's epochs (method A
with photometric augmentation: 100; method B with the adaptive colour step: 200), both
at once (one core and one torch thread each, through agents.sweep.run_jobs), and prints
JSON: per model and level, the mean and per-marker error and the direction accuracy.
Resumes: datasets and runs already in --out are kept.

    python benchmarks/every_level.py --out runs/every-level          # ~45 min on 2 cores
    python benchmarks/every_level.py --out runs/every-level-small --n 400 --epochs 40
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from agents.report import LEVELS, ReportConfig, _predict, datasets, metrics, models
from agents.sweep import run_jobs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="runs/every-level")
    ap.add_argument("--n", type=int, default=2200, help="training samples (10 %% held out)")
    ap.add_argument("--n-test", type=int, default=220, help="fresh test frames per level")
    ap.add_argument("--epochs", type=int, default=None, help="default: the recipe's (100 for A, 200 for B)")
    ap.add_argument("--backend", default="local", choices=["auto", "local", "ray"])
    args = ap.parse_args()

    from perception.dataset import load_dataset
    from perception.inference import BendingPerception

    r = ReportConfig(n_train=args.n, n_test=args.n_test, epochs=args.epochs).resolved()
    root = Path(args.out)
    root.mkdir(parents=True, exist_ok=True)
    want_data = ["train-every-level-realistic", *(f"test-{lv}-realistic" for lv in LEVELS)]
    data = {k: v for k, v in datasets(r).items() if k in want_data}
    run_jobs("agents.report:collect_job", [{"name": k, "out": str((root / "data" / k).resolve()), **v}
                                           for k, v in data.items() if not (root / "data" / k / "dataset.json").is_file()],
             root=root, backend=args.backend)
    plan = {k: v for k, v in models(r).items() if k in ("A-augment-every-level", "B-adaptive-every-level")}
    run_jobs("agents.report:train_job", [{"name": k, "out": str((root / "runs" / k).resolve()),
                                          "data_dir": str((root / "data" / v["data"]).resolve()), "seed": r["seed"], **v}
                                         for k, v in plan.items() if not (root / "runs" / k / "model.pt").is_file()],
             root=root, backend=args.backend)
    out = {"config": r, "results": {}}
    for name in plan:
        model = BendingPerception.load(root / "runs" / name)
        per_level = {lv: metrics(_predict(model, load_dataset(root / "data" / f"test-{lv}-realistic"))) for lv in LEVELS}
        out["results"][name] = {lv: {k: m[k] for k in ("marker_error_mean_mm", "per_marker_mean_mm", "direction_accuracy", "n")}
                                for lv, m in per_level.items()}
        worst = max(m["marker_error_mean_mm"] for m in per_level.values())
        worst_acc = min(m["direction_accuracy"] for m in per_level.values())
        out["results"][name]["target_met"] = bool(worst <= 0.5 and worst_acc >= 0.99)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
