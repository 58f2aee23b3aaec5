"""Is a loop model short of data, of training, or of capacity? And does mirroring help?

    python benchmarks/loop_fit.py --data data/loop --models loop-A runs/loop-A-mirror

For each model: the mean marker error on 600 training and 600 held-out frames of the
dataset it was trained on (equal errors: the network does not fit its own training
frames, so more frames alone will not help), and on rollout frames of the environments
(`agents.perception_eval.rollout_frames`, nominal and randomised) as it is, and averaged
over the frame and its three mirror images (left-right, up-down, both; the finger is
symmetric about both planes, so a mirrored frame is the mirrored pose: see
`perception.train.mirror_batch`). A model that reads the chamber pressures (`loop-AP`)
gets each frame's measured ones, mirrored with a mirrored frame. Errors are also split by the tip's distance from the
axis and by whether the yellow tip section is in sight in the CNN's view (at large
bends the blue section hides it from the camera at the base). Prints JSON.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from agents.perception_eval import forward_batches, rollout_frames
from perception.colour import YELLOW, ChannelRelation
from perception.dataset import load_dataset
from perception.inference import BendingPerception
from perception.directions import mirror_pressure
from perception.train import mirror_batch


def _forward(model: BendingPerception, images: np.ndarray,
             pressure_kpa: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None]:
    """The markers (N, 3, 3) mm and the predicted RMS error of each (N, 3) mm (None without
    the head); `pressure_kpa` (N, 4) the frames' measured pressures (read by `loop-AP`'s kind)."""
    _, markers, unc, _ = forward_batches(model, images, pressure_kpa if model.reads_pressure else None)
    return markers, (unc if model.has_uncertainty else None)


def mirrored(model: BendingPerception, images: np.ndarray, pressure_kpa: np.ndarray | None,
             as_is: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Markers of each frame and of its mirror images, mapped back to the frame's own pose
    (`mirror_batch` does both: a mirror is its own inverse; a mirrored frame's pressures
    are mirrored with it); `as_is`: the frames' own markers where already computed."""
    n = len(images)
    none = np.zeros(n, dtype=np.int64)
    out = {"as is": _forward(model, images, pressure_kpa)[0] if as_is is None else as_is}
    for name, (h, v) in {"left-right": (True, False), "up-down": (False, True), "both": (True, True)}.items():
        fh, fv = np.full(n, h), np.full(n, v)
        flipped, _, _ = mirror_batch(images, np.zeros((n, 3, 3)), none, fh, fv)
        p = None if pressure_kpa is None else mirror_pressure(pressure_kpa, fh, fv)
        _, out[name], _ = mirror_batch(np.zeros((n, 1, 1), np.uint8), _forward(model, flipped, p)[0], none, fh, fv)
    out["mean of the four"] = np.mean([out[k] for k in ("as is", "left-right", "up-down", "both")], axis=0)
    return out


def _summary(pred: np.ndarray, true: np.ndarray) -> dict[str, float]:
    err = np.linalg.norm(pred - true, axis=-1)
    return {"mean_mm": round(float(err.mean()), 3), "tip_mean_mm": round(float(err[:, 2].mean()), 3),
            "tip_p95_mm": round(float(np.percentile(err[:, 2], 95)), 3)}


def by_bend(pred: np.ndarray, true: np.ndarray, edges_mm: tuple[float, ...] = (0, 20, 40, 55, 80)) -> dict[str, object]:
    """Errors by how far the true tip is from the straight finger's axis, for bends mostly
    up/down and mostly left/right apart (the CNN's crop is the frame's full width but only
    its centred 329 of 480 rows)."""
    tip = true[:, 2]
    r = np.hypot(tip[:, 0], tip[:, 1])
    vertical = np.abs(tip[:, 1]) > np.abs(tip[:, 0])
    out: dict[str, object] = {}
    for name, side in (("up/down", vertical), ("left/right", ~vertical)):
        for lo, hi in zip(edges_mm[:-1], edges_mm[1:]):
            sel = side & (r >= lo) & (r < hi)
            if sel.any():
                out[f"{name}, {lo:g}-{hi:g} mm"] = {"frames": int(sel.sum()), **_summary(pred[sel], true[sel])}
    return out


# Yellow pixels (paper colour rule) in the 224x115 CNN view below which the tip section
# counts as out of sight: 20 of 25,760, a sliver (the straight finger shows 270, a full bend of one chamber 0).
TIP_IN_SIGHT_PX = 20


def tip_in_sight(views: np.ndarray) -> np.ndarray:
    """Whether each CNN view (N, 115, 224, 3) uint8 shows the yellow tip section (N,) bool:
    at least TIP_IN_SIGHT_PX pixels of the paper's colour rule's yellow."""
    rule = ChannelRelation()
    return np.array([(rule.classify(v) == YELLOW).sum() >= TIP_IN_SIGHT_PX for v in views], dtype=bool)


def by_tip_sight(pred: np.ndarray, true: np.ndarray, views: np.ndarray, unc: np.ndarray | None = None) -> dict[str, object]:
    """Errors of frames whose CNN view (N, 115, 224, 3) shows the yellow tip section and of
    those that do not, with the share of the summed marker error each holds, and with
    `unc` (N, 3) the model's mean predicted error of each marker there."""
    seen = tip_in_sight(views)
    per_marker = np.linalg.norm(pred - true, axis=-1)
    err = per_marker.mean(1)
    out: dict[str, object] = {}
    for name, sel in (("tip section in sight", seen), ("tip section out of sight", ~seen)):
        if sel.any():
            out[name] = {"frames": int(sel.sum()), "share_of_frames": round(float(sel.mean()), 3),
                         "share_of_error": round(float(err[sel].sum() / err.sum()), 3), **_summary(pred[sel], true[sel])}
            if unc is not None:
                out[name]["actual_error_per_marker_mm"] = per_marker[sel].mean(0).round(3).tolist()
                out[name]["predicted_error_per_marker_mm"] = np.nanmean(unc[sel], axis=0).round(3).tolist()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", required=True, help="the dataset the models were trained on")
    ap.add_argument("--models", nargs="+", default=["loop-A"])
    ap.add_argument("--frames", type=int, default=600, help="training and held-out frames each")
    ap.add_argument("--episodes", type=int, default=3, help="rollout episodes per policy and condition")
    ap.add_argument("--seed", type=int, default=555)
    args = ap.parse_args()
    torch.set_num_threads(1)
    ds = load_dataset(args.data)
    rng = np.random.default_rng(args.seed)
    split = {s: rng.choice(np.flatnonzero(ds.split == s), min(args.frames, int((ds.split == s).sum())), replace=False)
             for s in ("train", "test")}
    images = {s: np.stack([ds.load_image(int(i)) for i in idx]) for s, idx in split.items()}
    rollouts = {name: rollout_frames(args.episodes, args.seed, randomize=r) for name, r in (("nominal", False), ("randomized", True))}
    out: dict[str, object] = {"data": args.data, "dataset_sha256": ds.sha256, "seed": args.seed}
    for w in args.models:
        model = BendingPerception.load(w)
        res: dict[str, object] = {}
        for s in split:
            pred, unc = _forward(model, images[s], ds.pressure_kpa[split[s]])
            res[s] = _summary(pred, ds.markers_gt_mm[split[s]])
            views = np.stack([model.preprocessor.crop(im) for im in images[s]])
            res[f"{s}, by the tip section's sight"] = by_tip_sight(pred, ds.markers_gt_mm[split[s]], views, unc)
        for name, fr in rollouts.items():
            as_is, unc = _forward(model, fr.images, fr.pressure_kpa)
            preds = mirrored(model, fr.images, fr.pressure_kpa if model.reads_pressure else None, as_is)
            res[f"rollouts {name} ({len(fr.images)} frames)"] = {k: _summary(v, fr.markers_mm) for k, v in preds.items()}
            res[f"rollouts {name}, by the tip's distance from the axis"] = by_bend(as_is, fr.markers_mm)
            res[f"rollouts {name}, by the tip section's sight"] = by_tip_sight(as_is, fr.markers_mm, fr.images, unc)
        out[str(w)] = res
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
