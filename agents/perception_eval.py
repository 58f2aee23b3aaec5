"""Evaluate bending perception on freshly simulated frames, against the simulator's ground truth."""

from __future__ import annotations

import statistics
import time
from dataclasses import dataclass, replace
from typing import Any, Callable, Iterator

import numpy as np
import torch

from perception.inference import BendingPerception, plausible
from perception.directions import mirror_pressure
from perception.train import rank_correlation
from perception.dataset import row_markers
from perception.directions import DIRECTIONS
from softfinger_env.datagen.collect import CollectConfig, simulate

# Fresh test sets use seeds far from the training dataset's (seed 0).
EVAL_SEED = 10_000


def evaluate(
    model: BendingPerception,
    n_samples: int = 600,
    seed: int = EVAL_SEED,
    lighting: str = "common",
    batch_size: int = 64,
    frames: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
) -> dict[str, Any]:
    """Direction accuracy and marker errors on `n_samples` new frames (the collection's
    mix of pure, diagonal and mixed bends). Direction accuracy counts the frames whose
    bend has a defined direction (see perception.directions.direction_class)."""
    images, directions, markers = frames if frames is not None else simulate_test_frames(n_samples, seed, lighting)
    probs, pred = [], []
    for s in range(0, len(images), batch_size):
        p, m = model.forward(model.preprocess(images[s : s + batch_size]))
        probs.append(p)
        pred.append(m)
    prob = np.concatenate(probs)
    est = np.concatenate(pred)
    err = np.linalg.norm(est - markers, axis=-1)  # (N, 3) mm
    has = directions >= 0
    correct = prob.argmax(1) == directions
    per_direction = {}
    for k, name in enumerate(DIRECTIONS):
        sel = directions == k
        per_direction[name] = {
            "n": int(sel.sum()),
            "accuracy": float(correct[sel].mean()) if sel.any() else None,
            "marker_error_mean_mm": float(err[sel].mean()) if sel.any() else None,
        }
    per_direction["none (rest or diagonal)"] = {
        "n": int((~has).sum()),
        "accuracy": None,
        "marker_error_mean_mm": float(err[~has].mean()) if (~has).any() else None,
    }
    return {
        "method": model.method,
        "n_frames": int(len(images)),
        "n_with_direction": int(has.sum()),
        "lighting": lighting,
        "seed": seed,
        "direction_accuracy": float(correct[has].mean()) if has.any() else None,
        "marker_error_mean_mm": float(err.mean()),
        "marker_error_p95_mm": float(np.percentile(err, 95)),
        "per_marker_mean_mm": {f"{s} mm": float(err[:, i].mean()) for i, s in enumerate((40, 70, 100))},
        "per_marker_p95_mm": {f"{s} mm": float(np.percentile(err[:, i], 95)) for i, s in enumerate((40, 70, 100))},
        "per_direction": per_direction,
    }


# Every 6th camera frame: 12 frames a bending process, so even a few hundred frames span
# the whole rotation of pure, diagonal and mixed processes (20 processes).
EVAL_FRAME_STRIDE = 6


def simulate_test_frames(
    n_samples: int, seed: int = EVAL_SEED, lighting: str = "common", frame_stride: int = EVAL_FRAME_STRIDE
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(images (N, 480, 640, 3), direction classes (N,), ground-truth markers (N, 3, 3) mm)."""
    cfg = replace(CollectConfig(), n_samples=n_samples, seed=seed, lighting=lighting, test_fraction=0.0,
                  frame_stride=frame_stride)
    from tqdm.auto import tqdm

    images, dirs, markers = [], [], []
    for s in tqdm(simulate(cfg), total=n_samples, unit="frame", desc="simulate test frames", leave=False):
        images.append(s.image)
        dirs.append(s.row["direction_index"])
        markers.append(row_markers(s.row, "gt"))
    return np.stack(images), np.array(dirs, dtype=np.int64), np.array(markers, dtype=np.float64)


def latency(model: BendingPerception, images: np.ndarray, repeats: int | None = 200, batch_size: int = 64,
            batched: bool = True) -> dict[str, float | int]:
    """Preprocessing and CNN time per 640x480 frame on one thread, each and together: median
    and 5-95 % range (ms), over `repeats` frames (None: each of `images` once); with
    `batched`, also the throughput of batches of `batch_size` on torch's threads."""
    n = len(images) if repeats is None else repeats
    if n < 1 or len(images) == 0:
        raise ValueError(f"latency needs at least one frame and one repeat, got {len(images)} frames, repeats={repeats!r}")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        model.forward(model.preprocess(images[:1]))  # warm-up
        pre, cnn = [], []
        for i in range(n):
            t0 = time.perf_counter()
            x = model.preprocess(images[i % len(images)][None])
            t1 = time.perf_counter()
            model.forward(x)
            cnn.append(time.perf_counter() - t1)
            pre.append(t1 - t0)
    finally:
        torch.set_num_threads(threads)
    out: dict[str, float | int] = {"frames": n}
    for name, v in (("preprocess", pre), ("cnn", cnn), ("total", list(np.add(pre, cnn)))):
        ms = 1e3 * np.asarray(v)
        out[f"{name}_median_ms"] = float(statistics.median(ms))
        out[f"{name}_p5_ms"], out[f"{name}_p95_ms"] = (float(x) for x in np.percentile(ms, [5, 95]))
    # The names eval-perception's JSON has always had.
    out["one_thread_ms_per_frame_median"] = out["total_median_ms"]
    out["one_thread_preprocess_ms_median"] = out["preprocess_median_ms"]
    if batched:
        batch = images[:batch_size]
        model.forward(model.preprocess(batch))
        t0 = time.perf_counter()
        for _ in range(3):
            model.forward(model.preprocess(batch))
        out["batched_frames_per_s"] = 3 * len(batch) / (time.perf_counter() - t0)
        out["batch_size"] = len(batch)
        out["batched_threads"] = threads
    return out


# ---------------------------------------------------------------- rollouts: the frames users' controllers make
ROLLOUT_POLICIES = ("random_steps", "random_walk", "reach_feedforward")
HEATMAP_BINS = 8  # cells per axis of the command square [-1, 1]^2


@dataclass
class RolloutFrames:
    """CNN views from environment rollouts, with what was true when each was taken."""

    images: np.ndarray  # (N, 115, 224, 3) uint8
    markers_mm: np.ndarray  # (N, 3, 3) true markers, base frame
    net_command: np.ndarray  # (N, 2) measured pressures as a net command (x right, y down) / P_max
    policy: np.ndarray  # (N,) str
    lighting: np.ndarray  # (N,) str: the level in effect
    pressure_kpa: np.ndarray | None = None  # (N, 4) measured chamber pressures (for models that read them)

    def pressure(self, s: slice | np.ndarray, model: BendingPerception) -> np.ndarray | None:
        """Rows `s` of the pressures if `model` reads them, else None."""
        if not model.reads_pressure:
            return None
        if self.pressure_kpa is None:
            raise ValueError("these rollout frames were recorded without pressures, which the model reads")
        return self.pressure_kpa[s]


def _policy_actions(policy: str, env: Any, rng: np.random.Generator, steps: int) -> Iterator[np.ndarray]:
    """Actions of the scripted rollout policies (each a way controllers drive the finger)."""
    from softfinger_env.envs import pressure_to_action

    u = env.unwrapped
    if policy == "random_steps":
        # Steps between random commands held 5-15 steps: valve and bending transients,
        # the whole square including its full-pressure corners, opposing chambers together.
        a = np.zeros(4, np.float32)
        hold = 0
        for _ in range(steps):
            if hold == 0:
                corner = rng.random() < 0.3
                a = (rng.choice([-1.0, 1.0], 4) if corner else rng.uniform(-1, 1, 4)).astype(np.float32)
                hold = int(rng.integers(5, 16))
            hold -= 1
            yield a
    elif policy == "random_walk":
        for _ in range(steps):  # follow the Track target's own pressures (feedforward)
            yield pressure_to_action(u._moving.path(u.sim.time_s), u.max_kpa)
    elif policy == "reach_feedforward":
        for _ in range(steps):
            yield pressure_to_action(u.target.pressure_kpa, u.max_kpa)
    else:
        raise ValueError(f"rollout policy must be one of {ROLLOUT_POLICIES}, got {policy!r}")


def iter_episodes(
    n_episodes: int = 4,
    seed: int = EVAL_SEED,
    randomize: bool = False,
    lighting: str = "common",
    policies: tuple[str, ...] = ROLLOUT_POLICIES,
) -> Iterator[dict[str, Any]]:
    """Rollout episodes, one dict each: `policy`, `seed`, and per frame (the reset frame
    first, then every step's) `images` (T, 115, 224, 3) uint8, `markers_mm` (T, 3, 3),
    `pressure_kpa` (T, 4), `net_command` (T, 2), `lighting` (T,). Episode `ep` of the
    `p_i`-th policy is seeded `seed + 1000 * p_i + ep`."""
    import gymnasium as gym

    import softfinger_env  # noqa: F401

    if not (isinstance(n_episodes, int) and n_episodes > 0):
        raise ValueError(f"n_episodes must be a positive integer, got {n_episodes!r}")
    for p_i, policy in enumerate(policies):
        env_id, kw = ("SoftFingerTrack-v0", {"trajectory": "random_walk"}) if policy == "random_walk" else ("SoftFingerReach-v0", {})
        env = gym.make(env_id, obs_mode="image", lighting=lighting, randomize=randomize, **kw)
        steps = env.spec.max_episode_steps
        max_kpa = env.unwrapped.max_kpa
        try:
            for ep in range(n_episodes):
                ep_seed = seed + 1000 * p_i + ep
                obs, info = env.reset(seed=ep_seed)
                rng = np.random.default_rng(ep_seed)
                rows = [(obs, info)]
                for action in _policy_actions(policy, env, rng, steps):
                    obs, _, terminated, truncated, info = env.step(action)
                    rows.append((obs, info))
                    if terminated or truncated:
                        break
                pressure = np.array([i["pressure_kpa"] for _, i in rows], dtype=np.float64)
                frac = pressure / max_kpa
                yield {
                    "policy": policy,
                    "seed": ep_seed,
                    "images": np.stack([o["image"] for o, _ in rows]),
                    "markers_mm": np.array([i["markers_true_mm"] for _, i in rows]),
                    "pressure_kpa": pressure,
                    "net_command": np.stack([frac[:, 3] - frac[:, 2], frac[:, 1] - frac[:, 0]], axis=1),
                    "lighting": np.array([i["randomization"]["lighting"]["level"] if "randomization" in i else lighting
                                          for _, i in rows]),
                }
        finally:
            env.close()


def rollout_frames(
    n_episodes: int = 4,
    seed: int = EVAL_SEED,
    randomize: bool = False,
    lighting: str = "common",
    policies: tuple[str, ...] = ROLLOUT_POLICIES,
    frame_stride: int = 2,
    progress: bool = False,
    on_episode: Callable[[dict[str, Any]], None] | None = None,
) -> RolloutFrames:
    """Frames of `n_episodes` rollouts per policy (Reach for random steps and feedforward,
    Track's random walk), every `frame_stride`-th step (steps 0, stride, ...; not the
    reset frame), nominal or randomised (`iter_episodes`). `on_episode` is given each
    whole episode as it is made (a filter over time reads them in the same pass)."""
    if not (isinstance(frame_stride, int) and frame_stride > 0):
        raise ValueError(f"frame_stride must be a positive integer, got {frame_stride!r}")
    eps = iter_episodes(n_episodes, seed, randomize, lighting, policies)
    if progress:
        from tqdm import tqdm

        eps = tqdm(eps, total=n_episodes * len(policies), unit="episode", desc="rollouts")
    parts: dict[str, list[np.ndarray]] = {k: [] for k in ("images", "markers_mm", "net_command", "policy", "lighting", "pressure_kpa")}
    for e in eps:
        if on_episode is not None:
            on_episode(e)
        sel = slice(1, None, frame_stride)  # step t is row t + 1
        for k in ("images", "markers_mm", "net_command", "lighting", "pressure_kpa"):
            parts[k].append(e[k][sel])
        parts["policy"].append(np.array([e["policy"]] * len(e["images"][sel])))
    return RolloutFrames(*(np.concatenate(parts[k]) for k in ("images", "markers_mm", "net_command", "policy", "lighting")),
                         pressure_kpa=np.concatenate(parts["pressure_kpa"]))


def _stats(err: np.ndarray) -> dict[str, Any]:
    """Mean, p95 and max of (N, 3) per-marker errors, overall and per marker."""
    if len(err) == 0:
        return {"n": 0}
    return {
        "n": int(len(err)),
        "mean_mm": float(err.mean()),
        "p95_mm": float(np.percentile(err, 95)),
        "max_mm": float(err.max()),
        "tip_mean_mm": float(err[:, 2].mean()),
        "tip_p95_mm": float(np.percentile(err[:, 2], 95)),
        "per_marker": {f"{s} mm": {"mean": float(err[:, i].mean()), "p95": float(np.percentile(err[:, i], 95)),
                                  "max": float(err[:, i].max())} for i, s in enumerate((40, 70, 100))},
    }


def forward_batches(model: BendingPerception, images: np.ndarray, pressure_kpa: np.ndarray | None = None,
                    batch_size: int = 64, mirror_average: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """`model.forward_full` over frames (N, H, W, 3) in batches of `batch_size`:
    probabilities (N, 4), markers (N, 3, 3) mm, uncertainty (N, 3) mm and novelty (N,).
    `pressure_kpa` (N, 4): the measured pressures, for a model that reads them;
    `mirror_average`: each frame read with its mirror images (`perception.inference.mirror_averaged`)."""
    outs = [model.forward_full(model.preprocess(images[s : s + batch_size]),
                               None if pressure_kpa is None else pressure_kpa[s : s + batch_size], mirror_average)
            for s in range(0, len(images), batch_size)]
    probs, markers, unc, nov = (np.concatenate([o[k] for o in outs]) for k in range(4))
    return probs, markers, unc, nov


def rollout_report(err: np.ndarray, frames: RolloutFrames) -> dict[str, Any]:
    """Marker errors (N, 3) mm on rollout frames: overall, per policy, per lighting level,
    and the tip error's mean over a grid of the command square (HEATMAP_BINS per axis)."""
    edges = np.linspace(-1.0, 1.0, HEATMAP_BINS + 1)
    ix = np.clip(np.digitize(frames.net_command[:, 0], edges) - 1, 0, HEATMAP_BINS - 1)
    iy = np.clip(np.digitize(frames.net_command[:, 1], edges) - 1, 0, HEATMAP_BINS - 1)
    grid = np.full((HEATMAP_BINS, HEATMAP_BINS), np.nan)
    count = np.zeros((HEATMAP_BINS, HEATMAP_BINS), dtype=int)
    for y in range(HEATMAP_BINS):
        for x in range(HEATMAP_BINS):
            sel = (ix == x) & (iy == y)
            count[y, x] = int(sel.sum())
            if sel.any():
                grid[y, x] = float(err[sel, 2].mean())
    return {
        "overall": _stats(err),
        "per_policy": {p: _stats(err[frames.policy == p]) for p in dict.fromkeys(frames.policy.tolist())},
        "per_lighting": {lv: _stats(err[frames.lighting == lv]) for lv in dict.fromkeys(frames.lighting.tolist())},
        "heatmap": {
            "what": "tip marker error mean (mm) per cell of the net command (x = (right - left) / P_max, "
                    "y = (down - up) / P_max); rows y from -1 (up) to +1 (down)",
            "edges": edges.tolist(),
            "tip_error_mean_mm": [[None if np.isnan(v) else round(float(v), 4) for v in row] for row in grid],
            "frames": count.tolist(),
            "worst_cell_mm": float(np.nanmax(grid)) if np.isfinite(grid).any() else None,
        },
    }


def evaluate_rollouts(model: BendingPerception, frames: RolloutFrames, batch_size: int = 64,
                      mirror_average: bool = False) -> dict[str, Any]:
    """Marker errors on rollout frames: overall, per policy, per lighting level, and the
    tip error's mean over a grid of the command square (HEATMAP_BINS per axis).
    `mirror_average`: each frame read with its mirror images, averaged."""
    probs, markers, predicted, nov = forward_batches(model, frames.images, frames.pressure(slice(None), model), batch_size,
                                                     mirror_average)
    err = np.linalg.norm(markers - frames.markers_mm, axis=-1)
    flagged = ~plausible(markers, probs, nov, frames.images)
    return {
        "method": model.method,
        **rollout_report(err, frames),
        "implausible_frames": int(flagged.sum()),
        **({"uncertainty": {**uncertainty_vs_error(predicted, err), **_novelty_stats(nov)}}
           if model.has_uncertainty else {}),
    }


UNCERTAIN_MM = 2.0  # a predicted (or actual) tip error above this: the frame is not to be trusted for Reach's 2 mm


def uncertainty_vs_error(predicted_mm: np.ndarray, err_mm: np.ndarray) -> dict[str, Any]:
    """How the predicted error (N, 3) follows the actual one (N, 3): rank correlation,
    the actual error per quintile of the prediction, and how well "predicted tip error
    > UNCERTAIN_MM" finds the frames whose actual tip error is above it."""
    p, e = predicted_mm[:, 2], err_mm[:, 2]
    q = np.quantile(p, np.linspace(0, 1, 6))
    bins = np.clip(np.searchsorted(q, p, side="right") - 1, 0, 4)
    bad, warn = e > UNCERTAIN_MM, p > UNCERTAIN_MM
    return {
        "rank_corr_all_markers": rank_correlation(predicted_mm.ravel(), err_mm.ravel()),
        "rank_corr_tip": rank_correlation(p, e),
        "tip_by_predicted_quintile": [
            {"predicted_mm": [float(q[i]), float(q[i + 1])], "actual_mean_mm": float(e[bins == i].mean()),
             "actual_p95_mm": float(np.percentile(e[bins == i], 95))} for i in range(5) if (bins == i).any()
        ],
        "threshold_mm": UNCERTAIN_MM,
        "frames_warned": int(warn.sum()),
        "frames_over_threshold": int(bad.sum()),
        "recall": float((warn & bad).sum() / bad.sum()) if bad.any() else None,
        "precision": float((warn & bad).sum() / warn.sum()) if warn.any() else None,
        "tip_mean_mm_when_not_warned": float(e[~warn].mean()) if (~warn).any() else None,
        # Calibration: the actual RMS error over the predicted RMS, each marker (1: the size is right).
        "actual_over_predicted_rms": [float(np.sqrt((err_mm[:, k] ** 2).mean() / (predicted_mm[:, k] ** 2).mean()))
                                      if (predicted_mm[:, k] ** 2).mean() > 0 else None for k in range(err_mm.shape[1])],
    }


# The view flipped upside down is the finger mirrored in y (the camera's y points down).
_MIRROR_Y = np.array([1.0, -1.0, 1.0])


def _novelty_stats(novelty: np.ndarray) -> dict[str, float]:
    return {"novelty_median": float(np.median(novelty)), "novelty_p99": float(np.percentile(novelty, 99)),
            "frames_novel": int((novelty > 1).sum())}


def uncertainty_on_unfamiliar_frames(model: BendingPerception, frames: RolloutFrames, n: int = 200, seed: int = 0,
                                     batch_size: int = 64, mirror_average: bool = False) -> dict[str, Any]:
    """Uncertainty of the tip and novelty (medians over `n` rollout frames) on the frames
    as they are and made unlike anything in training: heavy sensor noise, colour channels
    swapped, uniform noise, all white; and, as controls that are still frames of this
    finger, the view flipped upside down (an up-bend seen as a down-bend) and ten times
    darker (about the darkest lighting level)."""
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(frames.images), size=min(n, len(frames.images)), replace=False)
    base = frames.images[pick]
    pressure = frames.pressure(pick, model)
    variants = {
        "as_rendered": base,
        "noise_std_40": np.clip(base + rng.normal(0, 40, base.shape), 0, 255).astype(np.uint8),
        "channels_swapped": base[..., ::-1].copy(),
        "uniform_noise": rng.integers(0, 256, base.shape, dtype=np.uint8),
        "all_white": np.full_like(base, 255),
        "control_flipped_vertically": base[:, ::-1].copy(),
        "control_ten_times_darker": (base // 10).astype(np.uint8),
    }
    if mirror_average:  # the flipped frame's four readings are the frame's own: no control
        del variants["control_flipped_vertically"]
    out: dict[str, Any] = {}
    for name, imgs in variants.items():
        p = pressure
        if p is not None and name == "control_flipped_vertically":  # an up-bend seen as a down-bend
            p = mirror_pressure(p, np.zeros(len(p), bool), np.ones(len(p), bool))
        _, markers, unc, nov = forward_batches(model, imgs, p, batch_size, mirror_average)
        truth = frames.markers_mm[pick] * (_MIRROR_Y if name == "control_flipped_vertically" else 1.0)
        err = np.linalg.norm(markers - truth, axis=-1)[:, 2]
        out[name] = {"uncertainty_tip_mm_median": float(np.median(unc[:, 2])),
                     "novelty_median": float(np.median(nov)),
                     "actual_tip_error_mm_median": float(np.median(err))}
    return out


def plot_heatmap(result: dict[str, Any], path: Any, title: str = "") -> None:
    """The command-square heat map of `evaluate_rollouts` as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from perception.files import save_figure

    h = result["heatmap"]
    grid = np.array([[np.nan if v is None else v for v in row] for row in h["tip_error_mean_mm"]], dtype=float)
    fig, ax = plt.subplots(figsize=(5.2, 4.4))
    im = ax.imshow(grid, origin="upper", extent=(-1, 1, 1, -1), cmap="magma", vmin=0.0)
    for y in range(grid.shape[0]):
        for x in range(grid.shape[1]):
            if not np.isnan(grid[y, x]):
                cx, cy = -1 + (x + 0.5) * 2 / grid.shape[1], -1 + (y + 0.5) * 2 / grid.shape[0]
                ax.text(cx, cy, f"{grid[y, x]:.1f}", ha="center", va="center", fontsize=7,
                        color="white" if grid[y, x] < 0.6 * np.nanmax(grid) else "black")
    ax.set_xlabel("net command x = (right - left) / P_max")
    ax.set_ylabel("net command y = (down - up) / P_max")
    ax.set_title(title or f"method {result['method']}: tip error (mm) over the command square", fontsize=9)
    fig.colorbar(im, ax=ax, label="tip marker error, mean (mm)")
    save_figure(fig, path, dpi=120)


def plot_marker_errors(results: dict[str, dict[str, Any]], path: Any, title: str) -> Any:
    """Bars of each model's mean (with p95 whiskers) marker error per marker: PNG.
    `results` maps model names to `evaluate`'s output."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from perception.files import save_figure

    names = list(results)
    fig, ax = plt.subplots(figsize=(6.4, 3.6), dpi=100)
    width = 0.8 / max(len(names), 1)
    for k, name in enumerate(names):
        labels = list(results[name]["per_marker_mean_mm"])
        mean = [results[name]["per_marker_mean_mm"][m] for m in labels]
        p95 = [results[name]["per_marker_p95_mm"][m] for m in labels]
        x = np.arange(len(labels)) + (k - (len(names) - 1) / 2) * width
        ax.bar(x, mean, width, label=name)
        ax.errorbar(x, mean, yerr=[np.zeros(len(mean)), np.subtract(p95, mean)], fmt="none", ecolor="k", capsize=3, lw=1)
    ax.set_xticks(np.arange(len(labels)), labels)
    ax.set_ylabel("marker error (mm): mean, whisker to p95")
    ax.set_title(title, fontsize=10)
    ax.legend(frameon=False)
    return save_figure(fig, path, dpi=100)
