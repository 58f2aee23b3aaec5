"""How often the camera at the base sees the tip section, and what the tip error is
where it does and where it does not, on `softfinger eval-perception --rollouts`' frames.
Prints JSON.

    python benchmarks/tip_visibility.py [--models loop-AP72k] [--episodes 10] [--pose-episodes 40] [--data D ...] [--out FILE]

- `in_sight`: a frame shows the tip section when its CNN view holds at least 20 yellow
  pixels by the paper's colour rule (`loop_fit.tip_in_sight`, the split loop_fit.py
  reports). The tip marker sits at the yellow section's far end, so where no yellow is
  in view the CNN cannot read the tip: it must infer it from the red and blue sections
  and the pressures.
- per model, mirror-averaged (the envs' default reading): the tip error's mean and p95
  on the frames in sight, on the others and on all, and what the tip p95 of all frames
  would be if the hidden ones were read as well as those in sight (each hidden frame
  given an in-sight frame's error, drawn with seed 0).
- `oracle_hidden_tip`: the tip inferred from the *true* first two markers and the
  measured pressures (`perception_levers.TipPrior`, an MLP fitted on state-mode rollouts
  of the same policies, seeds from 50,000, nominal and randomised, mirrored) on the
  hidden frames: how well the hidden tip can be inferred at all from what a perfect
  reading of the rest of the finger gives; and the tip p95 of all frames with the CNN's
  tip in sight and the oracle's on the hidden frames.
- `by_bend`: the share of frames, the share of them with the tip out of sight and the
  tip error, by how far the true tip lies off the finger's axis (mm); with `--data`,
  the same shares for those datasets' frames (ground truth), the distribution a model
  was trained on.
Seeds: the rollouts' (agents.perception_eval.EVAL_SEED).
"""

from __future__ import annotations

import argparse
import json

import softfinger_env  # noqa: F401  (first: headless GL before mujoco loads)

import numpy as np  # noqa: E402
import torch  # noqa: E402

from agents.perception_eval import EVAL_SEED, forward_batches, rollout_frames  # noqa: E402
from perception.inference import BendingPerception  # noqa: E402

BANDS_MM = ((0, 40), (40, 55), (55, 65), (65, 70), (70, 100))


def _tip(e: np.ndarray) -> dict[str, float]:
    if len(e) == 0:
        return {"frames": 0}
    return {"frames": int(len(e)), "tip_mean_mm": round(float(e.mean()), 3), "tip_p95_mm": round(float(np.percentile(e, 95)), 3)}


def split_by_sight(tip_err: np.ndarray, in_sight: np.ndarray, seed: int = 0) -> dict[str, object]:
    """Tip errors (N,) mm split by `in_sight` (N,) bool, and the p95 of all frames had the
    hidden ones been read as well as those in sight (each hidden frame given the error of
    an in-sight frame drawn at random with `seed`)."""
    seen, hidden = tip_err[in_sight], tip_err[~in_sight]
    out: dict[str, object] = {"all": _tip(tip_err), "in_sight": _tip(seen), "hidden": _tip(hidden),
                              "share_hidden": round(float((~in_sight).mean()), 3)}
    if len(seen) and len(hidden):
        swapped = np.concatenate([seen, np.random.default_rng(seed).choice(seen, size=len(hidden))])
        out["tip_p95_mm_if_hidden_read_as_in_sight"] = round(float(np.percentile(swapped, 95)), 3)
    return out


def bend_masks(tip_mm: np.ndarray) -> dict[str, np.ndarray]:
    """Each band of BANDS_MM's frames (N,) bool, by how far the tip (N, 3) mm lies off the axis."""
    off = np.linalg.norm(tip_mm[:, :2], axis=-1)
    return {f"{lo}-{hi}": (off >= lo) & (off < hi) for lo, hi in BANDS_MM}


def bend_shares(tip_mm: np.ndarray) -> dict[str, float]:
    """The share of frames by how far the tip (N, 3) mm lies off the axis."""
    if len(tip_mm) == 0:
        raise ValueError("no frames to share out by bend (a dataset without simulator truth?)")
    return {band: round(float(sel.mean()), 3) for band, sel in bend_masks(tip_mm).items()}


def main() -> None:
    # This folder's scripts (on sys.path when this one is run as a script).
    from loop_fit import TIP_IN_SIGHT_PX, tip_in_sight
    from perception_levers import TipPrior, check_rollout_arguments, poses, rollout_arguments

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    rollout_arguments(ap, ["loop-AP72k"])  # its --pose-episodes fit the oracle here
    ap.add_argument("--data", nargs="*", default=[], help="datasets whose frames' bend distribution to report beside")
    args = ap.parse_args()
    check_rollout_arguments(ap, args)
    datasets = None  # read first, so that a wrong --data fails before the rollouts
    if args.data:
        from perception.dataset import concat_datasets, load_dataset

        gt = concat_datasets([load_dataset(d) for d in args.data]).markers("ground_truth")
        gt = gt[np.all(np.isfinite(gt.reshape(len(gt), -1)), axis=1)]
        if len(gt) == 0:
            ap.error(f"--data {' '.join(args.data)}: no frame has the simulator's true markers (a recording?)")
        datasets = {"data": [str(d) for d in args.data], "frames": int(len(gt)), "by_bend_share": bend_shares(gt[:, 2])}
    torch.set_num_threads(1)
    models = {name: BendingPerception.load(name) for name in args.models}
    pose_markers, pose_pressure = poses(args.pose_episodes, 50_000)
    oracle = TipPrior(pose_markers, pose_pressure, use_pressure=True)
    result: dict[str, object] = {"models": args.models, "episodes": args.episodes, "tip_in_sight_px": TIP_IN_SIGHT_PX,
                                 "poses": len(pose_markers), "conditions": {}}
    for cond in ("nominal", "randomised"):
        fr = rollout_frames(n_episodes=args.episodes, seed=EVAL_SEED, randomize=cond == "randomised")
        true = fr.markers_mm
        in_sight = tip_in_sight(fr.images)
        ores = np.linalg.norm(oracle(true[:, :2], fr.pressure_kpa) - true[:, 2], axis=-1)
        c: dict[str, object] = {"frames": int(len(true)), "share_hidden": round(float((~in_sight).mean()), 3),
                                "oracle_hidden_tip": _tip(ores[~in_sight]), "models": {}}
        bands = bend_masks(true[:, 2])
        by_bend: dict[str, dict[str, object]] = {
            name: {"share_of_frames": round(float(sel.mean()), 3), "share_hidden": round(float((~in_sight[sel]).mean()), 3)}
            for name, sel in bands.items() if sel.any()}
        for name, m in models.items():
            mk = forward_batches(m, fr.images, fr.pressure(slice(None), m), 64, True)[1]
            e = np.linalg.norm(mk[:, 2] - true[:, 2], axis=-1)
            row = split_by_sight(e, in_sight)
            row["tip_p95_mm_cnn_in_sight_oracle_hidden"] = round(float(np.percentile(np.where(in_sight, e, ores), 95)), 3)
            c["models"][name] = row  # type: ignore[index]
            for band, sel in bands.items():
                if sel.any():
                    by_bend[band][f"{name}_tip_mean_mm"] = round(float(e[sel].mean()), 3)
        c["by_bend"] = by_bend
        result["conditions"][cond] = c  # type: ignore[index]
    if datasets is not None:
        result["datasets"] = datasets  # last, as before
    text = json.dumps(result, indent=2)
    print(text)
    if args.out is not None:
        from perception.files import atomic_write_text

        args.out.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(args.out, text + "\n")


if __name__ == "__main__":
    main()
