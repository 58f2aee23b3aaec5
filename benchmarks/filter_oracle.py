"""How far a marker filter over time could take the tip with a perfect reading of the
visible part of the finger: an upper bound for better CNNs under the same filter.
Prints JSON.

    python benchmarks/filter_oracle.py --run RUN [--hold-out-randomised 300] [--hold-out-nominal 68] [--epochs 60] [--out FILE]

`RUN` is a `softfinger train-filter` folder (its `episodes/`: rollout episodes read by
the CNN, with the true markers). Episodes numbered from `--hold-out-*` on (per policy)
are held out (the defaults: the last 60 randomised and 12 nominal of a folder made with
train-filter's defaults, 360 and 80; for the 0.26.0 filter's folder, 120 and 40, give
100 and 34); two filters are fitted on the rest with `fit_filter` (the shipped
filter's features and network), the same epochs and seed:
- `cnn`: on the CNN's markers, as `train-filter` does;
- `visible_exact`: the same, but the 40 and 70 mm markers given their true values (what
  the base camera sees well), the tip still the CNN's: how well the history and the
  pressures place the tip when the rest of the finger is known exactly.
For each, and for the CNN alone, the tip marker's mean, p95 and max on every step of
the held-out episodes (from the reset frame), nominal and randomised, and the same over
an episode's first second (steps 0-29 at 30 Hz, while the filter's stiffness estimate
forms) and after it. The held-out
episodes come from the training seeds (70,000+ randomised, 80,000+ nominal), not
eval-perception's; the figures compare the three on the same frames.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from agents.marker_filter import filtered_markers, fit_threads
from agents.perception_eval import ROLLOUT_POLICIES
from perception.temporal import Episode, fit_filter


def load_split(folder: Path, tag: str, hold_out: int) -> tuple[list[Episode], list[Episode]]:
    """A train-filter folder's `tag` ("randomised" / "nominal") episodes: (training, held out)."""
    train, test = [], []
    for policy in ROLLOUT_POLICIES:
        for f in sorted(folder.glob(f"{tag}-{policy}-*.npz")):
            with np.load(f) as z:
                ep = Episode(z["cnn_markers_mm"], z["pressure_kpa"], z["true_markers_mm"])
            (test if int(f.stem.rsplit("-", 1)[1]) >= hold_out else train).append(ep)
    return train, test


def visible_exact(ep: Episode) -> Episode:
    """`ep` with the 40 and 70 mm markers read exactly; the tip as the CNN read it."""
    m = ep.cnn_markers_mm.copy()
    m[:, :2] = ep.true_markers_mm[:, :2]
    return Episode(m, ep.pressure_kpa, ep.true_markers_mm)


EARLY_STEPS = 30  # an episode's first second at the environments' 30 Hz


def _stats(d: np.ndarray) -> dict[str, float]:
    d = d[np.isfinite(d)]
    return {"frames": int(len(d)), "tip_mean_mm": round(float(d.mean()), 3),
            "tip_p95_mm": round(float(np.percentile(d, 95)), 3), "tip_max_mm": round(float(d.max()), 2)}


def tip_stats(pred: list[np.ndarray], true: list[np.ndarray]) -> dict[str, object]:
    """Tip error figures over episodes (each (T, 3, 3) mm): all steps, the first second, the rest."""
    d = [np.linalg.norm(p[:, 2] - t[:, 2], axis=-1) for p, t in zip(pred, true)]
    return {**_stats(np.concatenate(d)), "first_second": _stats(np.concatenate([x[:EARLY_STEPS] for x in d])),
            "after": _stats(np.concatenate([x[EARLY_STEPS:] for x in d]))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True, help="a softfinger train-filter folder (its episodes/)")
    ap.add_argument("--hold-out-randomised", type=int, default=300, metavar="K",
                    help="randomised episodes K and on (per policy) are held out (default: %(default)s)")
    ap.add_argument("--hold-out-nominal", type=int, default=68, metavar="K",
                    help="nominal episodes K and on (per policy) are held out (default: %(default)s)")
    ap.add_argument("--epochs", type=int, default=60)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="also write the JSON here")
    args = ap.parse_args()
    folder = Path(args.run) / "episodes"
    if not folder.is_dir():
        raise SystemExit(f"{args.run}: no episodes/ folder (give a softfinger train-filter folder)")
    splits = {tag: load_split(folder, tag, k) for tag, k in (("randomised", args.hold_out_randomised),
                                                             ("nominal", args.hold_out_nominal))}
    for tag, (train, test) in splits.items():
        if not train or not test:
            raise SystemExit(f"{folder}: {len(train)} {tag} training and {len(test)} held-out episodes; "
                             f"both must be non-empty (change --hold-out-{tag})")
    train = [e for tr, _ in splits.values() for e in tr]
    meta = {"base_model": "oracle", "base_model_sha256": "-", "mirror_average": True}  # not saved
    out: dict[str, object] = {"run": str(args.run), "epochs": args.epochs, "seed": args.seed,
                              "episodes": {tag: {"train": len(tr), "held_out": len(te)} for tag, (tr, te) in splits.items()}}
    for tag, (_, test) in splits.items():
        out[f"cnn_alone/{tag}"] = tip_stats([e.cnn_markers_mm for e in test], [e.true_markers_mm for e in test])
    for name, view in (("cnn", lambda e: e), ("visible_exact", visible_exact)):
        with fit_threads():  # as train-filter fits (its result depends on the thread count)
            filt = fit_filter([view(e) for e in train], meta, epochs=args.epochs, seed=args.seed)
        for tag, (_, test) in splits.items():
            out[f"{name}_filter/{tag}"] = tip_stats(filtered_markers(filt, [view(e) for e in test]),
                                                    [e.true_markers_mm for e in test])
    text = json.dumps(out, indent=2)
    print(text)
    if args.out:
        from perception.files import atomic_write_text

        atomic_write_text(Path(args.out), text + "\n")


if __name__ == "__main__":
    main()
