"""`softfinger report`: the paper's experiments (§4, Figs. 4-11) as one generated report.

    from agents.report import ReportConfig, run_report
    run_report("runs/report", ReportConfig(quick=True))     # ~10 min here; the full setting is the paper's scale

It collects the datasets (2,200 samples, 10 % held out, as the paper; `quick`: fewer),
trains every model the experiments need through `agents.sweep.run_jobs` (local cores,
or Ray Tune when it is installed) and writes PNG figures and `report.md`, which puts
each of our numbers beside what the paper reports. Every experiment is measured on
fresh frames (sequences the training never saw, seeds 10,000+) and run twice: with the
ideal camera (the render) and with the realistic one (`SensorConfig.realistic()`:
vignetting, auto-exposure, noise that grows with the gain, white balance and its drift,
MJPEG), so that method A against method B is compared on the kind of frames a real
endoscope gives. Past the paper, two models trained on every light level with the
realistic camera (method B with the adaptive colour step, method A with photometric
augmentation) are measured in the four levels.

Everything lands in the output folder: `data/` (datasets), `runs/` (training runs,
each resumable), `eval/` (predictions per model and test set), the figures and
`report.md` / `report.json` (written last). An interrupted report started again
resumes; a finished one says so.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from perception.directions import DIRECTIONS
from perception.files import atomic_write_json, atomic_write_text, save_figure

LEVELS = ("dark", "a_bit_dark", "common", "bright")
CAMERAS = ("ideal", "realistic")
MARKERS = ("40 mm", "70 mm", "100 mm")
TEST_SEED = 10_000

# What the paper says, next to which each of our numbers is put (§4.2-4.4).
PAPER = {
    "fig5": "accuracy rises with lambda and saturates; at lambda = 1 it is 'steadily close to 100 %'",
    "fig6": "accuracy of each direction close to 100 % (bar chart, no numbers in the text)",
    "fig8": "beta = (10, 5, 3) instead of (1, 1, 1) lowers the tip marker's mean error by 'about 50 %' "
            "and the others' 'in different degrees'",
    "fig9": "method B's marker errors are lower than method A's, with smaller error bars",
    "fig10": "method B closer to the truth than A in bright, common and a-bit-dark light; A better than B "
             "in the dark (yellow read as blue)",
    "latency": "CNN 0-15 ms, image processing about 10 ms, together 0-25 ms (Intel i7-8700, 1,000 tests)",
    "fig4e": "predicted and true curves 'nearly the same', a few errors in the first (tip) marker",
}


@dataclass(frozen=True)
class ReportConfig:
    """The report's scale. `quick`: 400 training samples, 100 fresh test frames per light
    level, 40 epochs (at 12 the cosine schedule decays before the network leaves the
    predict-the-mean plateau on the ideal camera's dim frames: measured), three lambdas,
    labelled as such in the report; otherwise the paper's
    2,200 samples (10 % held out) and the training recipe's epochs (100 for A, 200 for B).
    Explicit values override either setting."""

    quick: bool = False
    n_train: int | None = None
    n_test: int | None = None
    epochs: int | None = None
    lambdas: tuple[float, ...] | None = None
    latency_frames: int | None = None
    curve_frames: int | None = None
    seed: int = 0
    backend: str = "auto"
    max_concurrent: int | None = None

    def resolved(self) -> dict[str, Any]:
        q = self.quick
        out = {
            "quick": q,
            "n_train": self.n_train or (400 if q else 2200),
            "n_test": self.n_test or (100 if q else 220),
            "epochs": self.epochs if self.epochs is not None else (40 if q else None),
            "lambdas": list(self.lambdas or ((0.1, 1.0, 10.0) if q else (0.01, 0.1, 0.3, 1.0, 3.0, 10.0))),
            "latency_frames": self.latency_frames or (100 if q else 1000),
            "curve_frames": self.curve_frames or (24 if q else 96),
            "seed": self.seed,
        }
        for key in ("n_train", "n_test", "latency_frames", "curve_frames"):
            if not (isinstance(out[key], int) and out[key] >= 4):
                raise ValueError(f"{key} must be an integer >= 4, got {out[key]!r}")
        if out["epochs"] is not None and not (isinstance(out["epochs"], int) and out["epochs"] >= 1):
            raise ValueError(f"epochs must be an integer >= 1 or None (the recipe's), got {out['epochs']!r}")
        if 1.0 not in out["lambdas"] or any(not (math.isfinite(v) and v >= 0) for v in out["lambdas"]):
            raise ValueError(f"lambdas must be values >= 0 that include 1 (the paper's choice), got {out['lambdas']!r}")
        return out


# ---------------------------------------------------------------------- the plan
def _finger(camera: str) -> Any:
    from softfinger_env import FingerConfig
    from softfinger_env.sim.config import SensorConfig

    return FingerConfig().replace(embedded_camera={"sensor": SensorConfig.realistic() if camera == "realistic" else SensorConfig()})


def datasets(r: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Dataset name -> collect job: the training sets and a fresh test set per level and camera."""
    out: dict[str, dict[str, Any]] = {}
    for cam in CAMERAS:
        out[f"train-{cam}"] = {"n": r["n_train"], "test_fraction": 0.1, "seed": r["seed"], "lighting": "common", "camera": cam}
    out["train-every-level-realistic"] = {"n": r["n_train"], "test_fraction": 0.1, "seed": r["seed"] + 1,
                                          "lighting": "every_level", "camera": "realistic"}
    for cam in CAMERAS:
        for k, level in enumerate(LEVELS):
            out[f"test-{level}-{cam}"] = {"n": r["n_test"], "test_fraction": 0.0, "seed": TEST_SEED + k,
                                          "lighting": level, "camera": cam}
    return out


def models(r: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Model name -> training job (data set, TrainConfig keywords)."""
    ep = {} if r["epochs"] is None else {"epochs": r["epochs"]}
    out: dict[str, dict[str, Any]] = {}
    for lam in r["lambdas"]:  # Fig. 5 (method A, the paper's first experiments), beta = (10, 5, 3)
        out[f"A-ideal-lambda{lam:g}"] = {"data": "train-ideal", "method": "A", "lam": lam, **ep}
    out["A-ideal-beta111"] = {"data": "train-ideal", "method": "A", "beta": [1.0, 1.0, 1.0], **ep}  # Fig. 8 scheme A
    out["B-ideal"] = {"data": "train-ideal", "method": "B", **ep}
    out["A-realistic"] = {"data": "train-realistic", "method": "A", **ep}
    out["B-realistic"] = {"data": "train-realistic", "method": "B", **ep}
    # Past the paper: every light, realistic camera.
    out["B-adaptive-every-level"] = {"data": "train-every-level-realistic", "method": "B", "adaptive_colour": True, **ep}
    out["A-augment-every-level"] = {"data": "train-every-level-realistic", "method": "A", "augment": True, **ep}
    return out


A_PAPER = "A-ideal-lambda1"  # method A with the paper's loss weights, ideal camera


# ---------------------------------------------------------------------- jobs (run by agents.sweep.run_jobs)
def collect_job(job: dict[str, Any], report: Callable[[dict[str, float]], None]) -> None:
    from softfinger_env.datagen.collect import CollectConfig, collect

    cfg = CollectConfig(n_samples=job["n"], test_fraction=job["test_fraction"], seed=job["seed"], lighting=job["lighting"])
    collect(job["out"], cfg, _finger(job["camera"]), progress=False)


def train_job(job: dict[str, Any], report: Callable[[dict[str, float]], None]) -> None:
    from perception.model import LossWeights
    from perception.train import TrainConfig, train

    kw = {k: v for k, v in job.items() if k in ("method", "epochs", "adaptive_colour", "augment")}
    beta = tuple(job.get("beta", (3.0, 5.0, 10.0)))
    cfg = TrainConfig(**kw, loss=LossWeights(beta=beta, lam=float(job.get("lam", 1.0))), seed=job["seed"], num_threads=1)
    if not (Path(job["out"]) / "model.pt").is_file():
        train(job["data_dir"], job["out"], cfg, progress=False)


# ---------------------------------------------------------------------- evaluation
def _predict(model: Any, ds: Any, batch: int = 64) -> dict[str, np.ndarray]:
    probs, markers = [], []
    for s in range(0, len(ds), batch):
        images = np.stack([ds.load_image(i) for i in range(s, min(s + batch, len(ds)))])
        p, m = model.forward(model.preprocess(images))
        probs.append(p)
        markers.append(m)
    return {"probs": np.concatenate(probs), "markers": np.concatenate(markers),
            "true": ds.markers_gt_mm, "direction": ds.direction_index}


def metrics(pred: dict[str, np.ndarray]) -> dict[str, Any]:
    """Direction accuracy (frames with a direction), confusion matrix, marker errors:
    mean and standard deviation per marker, overall and per true direction."""
    err = np.linalg.norm(pred["markers"] - pred["true"], axis=-1)  # (N, 3)
    d = pred["direction"]
    guess = pred["probs"].argmax(1)
    has = d >= 0
    conf = np.zeros((4, 4), int)
    for t, g in zip(d[has], guess[has]):
        conf[t, g] += 1
    per_dir = {}
    for k, name in enumerate(DIRECTIONS):
        sel = d == k
        per_dir[name] = {"n": int(sel.sum()),
                         "accuracy": float((guess[sel] == k).mean()) if sel.any() else None,
                         "mean_mm": [float(v) for v in err[sel].mean(0)] if sel.any() else None,
                         "std_mm": [float(v) for v in err[sel].std(0)] if sel.any() else None}
    return {"n": int(len(err)), "n_with_direction": int(has.sum()),
            "direction_accuracy": float((guess[has] == d[has]).mean()) if has.any() else None,
            "marker_error_mean_mm": float(err.mean()), "per_marker_mean_mm": [float(v) for v in err.mean(0)],
            "per_marker_std_mm": [float(v) for v in err.std(0)], "per_direction": per_dir, "confusion": conf.tolist()}


def curve_frames(n: int, camera: str, seed: int) -> dict[str, np.ndarray]:
    """Fresh frames of single-chamber bends (a pressure step held 0.3-1.5 s: moving and settled
    shapes) with the true backbone (20 stations) and markers."""
    from softfinger_env import FingerSim

    rng = np.random.default_rng(seed)
    frames, backbones, markers, dirs = [], [], [], []
    with FingerSim(_finger(camera)) as sim:
        for i in range(n):
            k = i % 4
            p = np.zeros(4)
            p[k] = rng.uniform(30, 100)
            sim.reset(seed=int(rng.integers(2**31)))
            sim.set_pressure_command(p)
            sim.advance(float(rng.uniform(0.3, 1.5)))
            frames.append(sim.render_embedded())
            m = sim.markers_mm()
            backbones.append(sim.backbone_mm(20) - m[0])
            markers.append(m[1:] - m[0])
            dirs.append(k)
    return {"images": np.stack(frames), "backbone": np.stack(backbones), "markers": np.stack(markers),
            "direction": np.array(dirs)}


def _curve_errors(model: Any, cf: dict[str, np.ndarray]) -> dict[str, Any]:
    from perception.curve import bezier_curve, interpolating_curve

    _, pred = model.forward(model.preprocess(cf["images"]))
    out: dict[str, list[float]] = {"bezier": [], "interpolating": [], "bezier_true_markers": [],
                                   "interpolating_true_markers": []}
    for mk, bb, true_mk in zip(pred, cf["backbone"], cf["markers"]):
        for name, pts in (("bezier", bezier_curve(np.vstack([np.zeros(3), mk]), 200)),
                          ("interpolating", interpolating_curve(np.vstack([np.zeros(3), mk]), 200)),
                          ("bezier_true_markers", bezier_curve(np.vstack([np.zeros(3), true_mk]), 200)),
                          ("interpolating_true_markers", interpolating_curve(np.vstack([np.zeros(3), true_mk]), 200))):
            # distance from each true backbone station to the curve, averaged
            d = np.linalg.norm(bb[:, None, :] - pts[None, :, :], axis=-1).min(axis=1)
            out[name].append(float(d.mean()))
    return {k: {"mean_mm": float(np.mean(v)), "p95_mm": float(np.percentile(v, 95))} for k, v in out.items()} | {
        "pred": pred}


# ---------------------------------------------------------------------- the report
def run_report(out: str | os.PathLike[str], config: ReportConfig | None = None, progress: bool = True,
               say: Callable[[str], None] = print) -> Path:
    """Run (or resume) the report in `out`; returns report.md's path."""
    from perception.dataset import load_dataset
    from perception.inference import BendingPerception

    from .sweep import run_jobs

    cfg = config or ReportConfig()
    r = cfg.resolved()
    root = Path(out)
    done = root / "report.json"
    if done.is_file():
        prev = json.loads(done.read_text())
        if prev.get("config") != r:
            raise ValueError(f"{root} holds a report of another configuration ({prev.get('config')}); choose another --out")
        say(f"{root}: the report is already complete; nothing to do")
        return root / "report.md"
    root.mkdir(parents=True, exist_ok=True)
    cfg_path = root / "report_config.json"
    if cfg_path.is_file() and json.loads(cfg_path.read_text()) != r:
        raise ValueError(f"{root} holds a partial report of another configuration; choose another --out")
    atomic_write_json(cfg_path, r)
    started = time.perf_counter()

    data = datasets(r)
    todo = [{"name": k, "out": str((root / "data" / k).resolve()), **v} for k, v in data.items()
            if not (root / "data" / k / "dataset.json").is_file()]
    work = {"datasets": [len(todo), len(data)]}
    say(f"collecting {len(todo)} of {len(data)} datasets")
    run_jobs("agents.report:collect_job", todo, root=root, backend=cfg.backend, max_concurrent=cfg.max_concurrent)
    plan = models(r)
    todo = [{"name": k, "out": str((root / "runs" / k).resolve()), "data_dir": str((root / "data" / v["data"]).resolve()),
             "seed": r["seed"], **v} for k, v in plan.items() if not (root / "runs" / k / "model.pt").is_file()]
    work["models"] = [len(todo), len(plan)]
    say(f"training {len(todo)} of {len(plan)} models")
    run_jobs("agents.report:train_job", todo, root=root, backend=cfg.backend, max_concurrent=cfg.max_concurrent)

    say("evaluating")
    loaded = {name: BendingPerception.load(root / "runs" / name) for name in plan}
    tests = {f"{lv}-{cam}": load_dataset(root / "data" / f"test-{lv}-{cam}") for cam in CAMERAS for lv in LEVELS}
    results: dict[str, dict[str, Any]] = {}
    preds: dict[tuple[str, str], dict[str, np.ndarray]] = {}
    pairs = [(m, t) for m in plan for t in tests if _wanted(m, t)]
    from tqdm.auto import tqdm

    for m, t in tqdm(pairs, desc="evaluate", unit="pair", disable=not progress):
        preds[(m, t)] = p = _predict(loaded[m], tests[t])
        results.setdefault(m, {})[t] = metrics(p)
    from agents.perception_eval import latency as perception_latency

    lat_images = np.stack([tests["common-ideal"].load_image(i % len(tests["common-ideal"]))
                           for i in range(r["latency_frames"])])
    latency = {m: perception_latency(loaded[m], lat_images, repeats=None, batched=False) for m in (A_PAPER, "B-ideal")}
    curves = {cam: curve_frames(r["curve_frames"], cam, TEST_SEED + 100) for cam in CAMERAS}
    curve_err = {"A-ideal": _curve_errors(loaded[A_PAPER], curves["ideal"]), "B-ideal": _curve_errors(loaded["B-ideal"], curves["ideal"]),
                 "A-realistic": _curve_errors(loaded["A-realistic"], curves["realistic"]),
                 "B-realistic": _curve_errors(loaded["B-realistic"], curves["realistic"])}

    say("writing figures")
    figs = _figures(root, r, plan, results, preds, tests, curves, curve_err)
    summary = {
        "config": r, "paper": PAPER, "results": results, "latency": latency,
        "curves": {k: {kk: vv for kk, vv in v.items() if kk != "pred"} for k, v in curve_err.items()},
        "figures": figs, "wall_s": time.perf_counter() - started, "work": work,
    }
    text = _markdown(summary)
    atomic_write_text(root / "report.md", text)
    atomic_write_json(done, json.loads(json.dumps(summary)))
    say(f"wrote {root / 'report.md'}")
    return root / "report.md"


def _wanted(model: str, test: str) -> bool:
    """Which test sets each model is measured on: all four levels for the lighting
    experiment's models, common light of its own camera for the rest."""
    level, cam = test.rsplit("-", 1)
    if model in (A_PAPER, "B-ideal"):
        return cam == "ideal"
    if model in ("A-realistic", "B-realistic", "B-adaptive-every-level", "A-augment-every-level"):
        return cam == "realistic"
    return test == "common-ideal"


# ---------------------------------------------------------------------- figures
def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _error_bars(ax: Any, series: Sequence[tuple[str, dict[str, Any]]], title: str) -> None:
    """Mean +- std error of each marker, per bending direction, for each (label, metrics)."""
    width = 0.8 / (len(series) * 3)
    for s, (label, m) in enumerate(series):
        for j in range(3):
            x = np.arange(4) + (s * 3 + j - (len(series) * 3 - 1) / 2) * width
            mean = [(m["per_direction"][d]["mean_mm"] or [np.nan] * 3)[j] for d in DIRECTIONS]
            std = [(m["per_direction"][d]["std_mm"] or [np.nan] * 3)[j] for d in DIRECTIONS]
            ax.bar(x, mean, width, yerr=std, capsize=2, color=f"C{s}", alpha=0.45 + 0.25 * j,
                   label=f"{label}: {MARKERS[j]}")
    ax.set_xticks(np.arange(4), DIRECTIONS)
    ax.set_ylabel("marker error (mm), mean +- std")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=6, ncol=2)


def _figures(root: Path, r: dict[str, Any], plan: dict[str, Any], results: dict[str, Any], preds: dict[Any, Any],
             tests: dict[str, Any], curves: dict[str, Any], curve_err: dict[str, Any]) -> dict[str, str]:
    import csv

    plt = _plt()
    figs: dict[str, str] = {}
    tag = " (quick setting)" if r["quick"] else ""
    # Fig. 5: accuracy against lambda, and the validation accuracy during training.
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.6))
    lams = r["lambdas"]
    acc = [results[f"A-ideal-lambda{lam:g}"]["common-ideal"]["direction_accuracy"] for lam in lams]
    err = [results[f"A-ideal-lambda{lam:g}"]["common-ideal"]["marker_error_mean_mm"] for lam in lams]
    ax[0].semilogx(lams, acc, "o-", label="direction accuracy")
    ax[0].set_xlabel("lambda (beta = 10, 5, 3)")
    ax[0].set_ylabel("direction accuracy, fresh frames")
    a2 = ax[0].twinx()
    a2.semilogx(lams, err, "s--", color="C1", label="marker error")
    a2.set_ylabel("mean marker error (mm)", color="C1")
    for lam in lams:
        with open(root / "runs" / f"A-ideal-lambda{lam:g}" / "log.csv") as f:
            rows = list(csv.DictReader(f))
        ax[1].plot([int(x["epoch"]) for x in rows], [float(x["val_direction_accuracy"]) for x in rows], label=f"lambda {lam:g}")
    ax[1].set_xlabel("epoch")
    ax[1].set_ylabel("validation direction accuracy")
    ax[1].legend(fontsize=7)
    fig.suptitle(f"Fig. 5: accuracy against the loss weight lambda, method A{tag}", fontsize=10)
    figs["fig5"] = save_figure(fig, root / "fig5_lambda.png").name
    # Fig. 6: accuracy per direction and the confusion matrix.
    fig, ax = plt.subplots(1, 3, figsize=(12, 3.6))
    for i, (m, t) in enumerate(((A_PAPER, "common-ideal"), ("B-ideal", "common-ideal"))):
        res = results[m][t]
        ax[0].bar(np.arange(4) + (i - 0.5) * 0.4, [res["per_direction"][d]["accuracy"] or 0 for d in DIRECTIONS], 0.4,
                  label=f"method {m[0]}")
        conf = np.asarray(res["confusion"])
        ax[1 + i].imshow(conf, cmap="Blues")
        for (a, b), v in np.ndenumerate(conf):
            ax[1 + i].text(b, a, str(v), ha="center", va="center", fontsize=8)
        ax[1 + i].set_xticks(range(4), DIRECTIONS)
        ax[1 + i].set_yticks(range(4), DIRECTIONS)
        ax[1 + i].set_xlabel("predicted")
        ax[1 + i].set_ylabel("true")
        ax[1 + i].set_title(f"method {m[0]}: confusion", fontsize=9)
    ax[0].set_xticks(range(4), DIRECTIONS)
    ax[0].set_ylim(0, 1.05)
    ax[0].set_ylabel("accuracy")
    ax[0].legend(fontsize=7)
    fig.suptitle(f"Fig. 6: accuracy of each bending direction, fresh frames, common light{tag}", fontsize=10)
    figs["fig6"] = save_figure(fig, root / "fig6_accuracy_per_direction.png").name
    # Fig. 7: predicted against true dots in the plane of bending, schemes A and B.
    fig, ax = plt.subplots(2, 4, figsize=(13, 6))
    for row, m in enumerate(("A-ideal-beta111", A_PAPER)):
        p = preds[(m, "common-ideal")]
        for k, d in enumerate(DIRECTIONS):
            sel = p["direction"] == k
            axis = 1 if d in ("up", "down") else 0  # y for up/down, x for left/right; z along the finger
            for j in range(3):
                ax[row, k].scatter(p["true"][sel, j, axis], p["true"][sel, j, 2], s=6, c="C0", label="true" if j == 0 else None)
                ax[row, k].scatter(p["markers"][sel, j, axis], p["markers"][sel, j, 2], s=6, c="C3", marker="x",
                                   label="predicted" if j == 0 else None)
            ax[row, k].set_title(f"{d}, beta = {'1, 1, 1' if row == 0 else '10, 5, 3'}", fontsize=8)
            ax[row, k].set_xlabel("y (mm)" if axis == 1 else "x (mm)")
            ax[row, k].set_ylabel("z (mm)")
            ax[row, k].set_aspect("equal", adjustable="datalim")
    ax[0, 0].legend(fontsize=7)
    fig.suptitle(f"Fig. 7: marker dots, predicted and true, in the plane of bending (method A){tag}", fontsize=10)
    figs["fig7"] = save_figure(fig, root / "fig7_marker_distributions.png").name
    # Fig. 8: loss-weight schemes.
    fig, ax = plt.subplots(figsize=(8, 3.8))
    _error_bars(ax, [("beta 1,1,1", results["A-ideal-beta111"]["common-ideal"]),
                     ("beta 10,5,3", results[A_PAPER]["common-ideal"])], "")
    fig.suptitle(f"Fig. 8: loss-weight schemes, method A, lambda = 1{tag}", fontsize=10)
    figs["fig8"] = save_figure(fig, root / "fig8_schemes.png").name
    # Fig. 9: method A against B, ideal and realistic camera.
    fig, ax = plt.subplots(1, 2, figsize=(13, 3.8))
    for i, cam in enumerate(CAMERAS):
        a = results[A_PAPER if cam == "ideal" else "A-realistic"][f"common-{cam}"]
        b = results["B-ideal" if cam == "ideal" else "B-realistic"][f"common-{cam}"]
        _error_bars(ax[i], [("method A", a), ("method B", b)], f"{cam} camera")
    fig.suptitle(f"Fig. 9: method A against method B, common light{tag}", fontsize=10)
    figs["fig9"] = save_figure(fig, root / "fig9_methods.png").name
    # Figs. 10-11: the four light levels.
    fig, ax = plt.subplots(1, 2, figsize=(12, 3.8))
    rows = [("A, ideal", A_PAPER, "ideal"), ("B, ideal", "B-ideal", "ideal"), ("A, realistic", "A-realistic", "realistic"),
            ("B, realistic", "B-realistic", "realistic"), ("A + augment, every level", "A-augment-every-level", "realistic"),
            ("B adaptive, every level", "B-adaptive-every-level", "realistic")]
    for i, (label, m, cam) in enumerate(rows):
        e = [results[m][f"{lv}-{cam}"]["marker_error_mean_mm"] for lv in LEVELS]
        a = [results[m][f"{lv}-{cam}"]["direction_accuracy"] for lv in LEVELS]
        ax[0].plot(range(4), e, "o-", label=label, color=f"C{i}")
        ax[1].plot(range(4), a, "o-", label=label, color=f"C{i}")
    for a_ in ax:
        a_.set_xticks(range(4), LEVELS)
    ax[0].set_yscale("log")
    ax[0].set_ylabel("mean marker error (mm)")
    ax[1].set_ylabel("direction accuracy")
    ax[1].legend(fontsize=7)
    fig.suptitle(f"Fig. 10: trained in common light (or every level), tested in each{tag}", fontsize=10)
    figs["fig10"] = save_figure(fig, root / "fig10_lighting.png").name
    from perception.preprocess import MethodB

    fig, ax = plt.subplots(5, 4, figsize=(12, 7))
    for c, lv in enumerate(LEVELS):
        frames = {cam: tests[f"{lv}-{cam}"].load_image(0) for cam in CAMERAS}
        for rr, (label, image) in enumerate((("ideal frame", frames["ideal"]), ("realistic frame", frames["realistic"]),
                                             ("B, ideal", MethodB().boundary(frames["ideal"])),
                                             ("B, realistic", MethodB().boundary(frames["realistic"])),
                                             ("B adaptive, realistic", MethodB(adaptive=True).boundary(frames["realistic"])))):
            ax[rr, c].imshow(image, cmap="gray" if image.ndim == 2 else None)
            ax[rr, c].set_xticks([])
            ax[rr, c].set_yticks([])
            if c == 0:
                ax[rr, c].set_ylabel(label, fontsize=7)
            if rr == 0:
                ax[rr, c].set_title(lv, fontsize=9)
    fig.suptitle(f"Fig. 11: the boundary images in each light{tag}", fontsize=10)
    figs["fig11"] = save_figure(fig, root / "fig11_boundaries.png").name
    # Fig. 4(e): curves.
    from perception.curve import bezier_curve

    fig, ax = plt.subplots(1, 4, figsize=(13, 3.6))
    cf, ce = curves["ideal"], curve_err["B-ideal"]
    for k in range(4):
        i = int(np.flatnonzero(cf["direction"] == k)[0])
        axis = 1 if k < 2 else 0
        true_curve = bezier_curve(np.vstack([np.zeros(3), cf["markers"][i]]), 100)
        pred_curve = bezier_curve(np.vstack([np.zeros(3), ce["pred"][i]]), 100)
        ax[k].plot(cf["backbone"][i][:, axis], cf["backbone"][i][:, 2], "k-", lw=3, alpha=0.3, label="true backbone")
        ax[k].plot(true_curve[:, axis], true_curve[:, 2], "C0-", label="Bezier, true dots")
        ax[k].plot(pred_curve[:, axis], pred_curve[:, 2], "C3--", label="Bezier, predicted dots")
        ax[k].set_aspect("equal", adjustable="datalim")
        ax[k].set_title(DIRECTIONS[k], fontsize=9)
    ax[0].legend(fontsize=7)
    fig.suptitle(f"Fig. 4(e): bend curves from the predicted dots (method B, ideal camera){tag}", fontsize=10)
    figs["fig4e"] = save_figure(fig, root / "fig4e_curves.png").name
    return figs


# ---------------------------------------------------------------------- markdown
def _mm(v: float | None) -> str:
    return "-" if v is None else f"{v:.2f}"


def _pct(v: float | None) -> str:
    return "-" if v is None else f"{100 * v:.1f} %"


def _markdown(s: dict[str, Any]) -> str:
    r, res = s["config"], s["results"]
    L: list[str] = []
    add = L.append
    add("# The paper's experiments, reproduced in simulation")
    add("")
    if r["quick"]:
        add(f"**Quick setting**: {r['n_train']} training samples (10 % held out), {r['epochs']} epochs, "
            f"{r['n_test']} fresh test frames per light level, lambdas {r['lambdas']}. The paper's scale is "
            "`softfinger report` without `--quick`; these numbers are smaller runs, not the paper's protocol.")
    else:
        add(f"Paper scale: {r['n_train']} samples, 10 % held out; the recipe's epochs; {r['n_test']} fresh test frames "
            "per light level.")
    add("")
    add("Every figure is measured on fresh frames (sequences no training saw, seeds 10,000+). Errors are the distance "
        "between predicted and true marker (mm); markers at 40, 70 and 100 mm along the finger. The realistic camera is "
        "`SensorConfig.realistic()` (vignetting, auto-exposure, noise growing with the gain, white balance and its "
        f"drift, MJPEG). This run collected {s['work']['datasets'][0]} of {s['work']['datasets'][1]} datasets and trained "
        f"{s['work']['models'][0]} of {s['work']['models'][1]} models in {s['wall_s'] / 60:.1f} min"
        + (" (the others were kept from an earlier, interrupted run)."
           if s["work"]["datasets"][0] < s["work"]["datasets"][1] or s["work"]["models"][0] < s["work"]["models"][1] else "."))
    add("")
    lams = r["lambdas"]
    add("## Fig. 5: accuracy against lambda (method A)")
    add("")
    add(f"Paper: {PAPER['fig5']}. ![]({s['figures']['fig5']})")
    add("")
    add("| lambda | " + " | ".join(f"{v:g}" for v in lams) + " |")
    add("| --- | " + " | ".join("---" for _ in lams) + " |")
    add("| direction accuracy | " + " | ".join(_pct(res[f"A-ideal-lambda{v:g}"]["common-ideal"]["direction_accuracy"]) for v in lams) + " |")
    add("| mean marker error (mm) | " + " | ".join(_mm(res[f"A-ideal-lambda{v:g}"]["common-ideal"]["marker_error_mean_mm"]) for v in lams) + " |")
    add("")
    add("## Fig. 6: accuracy of each direction")
    add("")
    add(f"Paper: {PAPER['fig6']}. ![]({s['figures']['fig6']})")
    add("")
    add("| method | " + " | ".join(DIRECTIONS) + " | all |")
    add("| --- | --- | --- | --- | --- | --- |")
    for m in (A_PAPER, "B-ideal"):
        x = res[m]["common-ideal"]
        add(f"| {m[0]} | " + " | ".join(_pct(x["per_direction"][d]["accuracy"]) for d in DIRECTIONS) + f" | {_pct(x['direction_accuracy'])} |")
    add("")
    add("## Figs. 7-8: loss-weight schemes (method A, lambda = 1)")
    add("")
    a, b = res["A-ideal-beta111"]["common-ideal"], res[A_PAPER]["common-ideal"]
    tip_change = b["per_marker_mean_mm"][2] / a["per_marker_mean_mm"][2] - 1
    add(f"Paper: {PAPER['fig8']}. Here the tip marker's mean error goes {_mm(a['per_marker_mean_mm'][2])} -> "
        f"{_mm(b['per_marker_mean_mm'][2])} mm ({100 * tip_change:+.0f} %; the paper: about -50 %). "
        f"![]({s['figures']['fig7']}) ![]({s['figures']['fig8']})")
    add("")
    add("| beta | 40 mm: mean / std | 70 mm | 100 mm (tip) |")
    add("| --- | --- | --- | --- |")
    for label, x in (("1, 1, 1", a), ("10, 5, 3", b)):
        add(f"| {label} | " + " | ".join(f"{_mm(m)} / {_mm(sd)}" for m, sd in zip(x["per_marker_mean_mm"], x["per_marker_std_mm"])) + " |")
    add("")
    add("## Fig. 9: method A against method B, ideal and realistic camera")
    add("")
    add(f"Paper: {PAPER['fig9']}. ![]({s['figures']['fig9']})")
    add("")
    add("| camera | method | mean marker error (mm) | 40 / 70 / 100 mm mean (mm) | direction accuracy |")
    add("| --- | --- | --- | --- | --- |")
    verdict = []
    for cam, (ma, mb) in (("ideal", (A_PAPER, "B-ideal")), ("realistic", ("A-realistic", "B-realistic"))):
        xa, xb = res[ma][f"common-{cam}"], res[mb][f"common-{cam}"]
        for name, x in (("A", xa), ("B", xb)):
            add(f"| {cam} | {name} | {_mm(x['marker_error_mean_mm'])} | " + " / ".join(_mm(v) for v in x["per_marker_mean_mm"])
                + f" | {_pct(x['direction_accuracy'])} |")
        better = "B" if xb["marker_error_mean_mm"] < xa["marker_error_mean_mm"] else "A"
        verdict.append(f"with the {cam} camera method {better} is the more precise")
    add("")
    add("Here " + "; ".join(verdict) + " (the paper: B).")
    add("")
    add("## Figs. 10-11: lighting (trained in common light, tested in each)")
    add("")
    add(f"Paper: {PAPER['fig10']}. ![]({s['figures']['fig10']}) ![]({s['figures']['fig11']})")
    add("")
    add("| model | camera | " + " | ".join(LEVELS) + " |")
    add("| --- | --- | --- | --- | --- | --- |")
    for label, m, cam in (("A", A_PAPER, "ideal"), ("B", "B-ideal", "ideal"), ("A", "A-realistic", "realistic"),
                          ("B", "B-realistic", "realistic"), ("past the paper: A + augmentation, every level", "A-augment-every-level", "realistic"),
                          ("past the paper: B adaptive, every level", "B-adaptive-every-level", "realistic")):
        add(f"| {label} | {cam} | " + " | ".join(
            f"{_mm(res[m][f'{lv}-{cam}']['marker_error_mean_mm'])} mm, {_pct(res[m][f'{lv}-{cam}']['direction_accuracy'])}"
            for lv in LEVELS) + " |")
    best = {m: max(res[m][f"{lv}-realistic"]["marker_error_mean_mm"] for lv in LEVELS) for m in ("B-adaptive-every-level", "A-augment-every-level")}
    worst_acc = {m: min((res[m][f"{lv}-realistic"]["direction_accuracy"] or 0) for lv in LEVELS) for m in best}
    add("")
    add("Target past the paper: mean marker error <= 0.5 mm and direction accuracy >= 99 % in every level with the "
        "realistic camera. " + "; ".join(
            f"{m}: worst level {_mm(best[m])} mm, {_pct(worst_acc[m])} ({'met' if best[m] <= 0.5 and worst_acc[m] >= 0.99 else 'not met'})"
            for m in best) + ".")
    add("")
    add("## §4.3: latency (one thread, per 640x480 frame)")
    add("")
    add(f"Paper: {PAPER['latency']}.")
    add("")
    add("| method | preprocessing: median (5-95 %) | CNN | total |")
    add("| --- | --- | --- | --- |")
    for m, x in s["latency"].items():
        add(f"| {m[0]} | " + " | ".join(f"{x[f'{k}_median_ms']:.2f} ms ({x[f'{k}_p5_ms']:.2f}-{x[f'{k}_p95_ms']:.2f})"
                                      for k in ("preprocess", "cnn", "total")) + " |")
    add("")
    add("## Fig. 4(e): bend curves")
    add("")
    add(f"Paper: {PAPER['fig4e']}; it could not measure the whole backbone. Here: mean distance from the true backbone "
        f"(20 stations) to the curve through the predicted dots, {r['curve_frames']} fresh frames of single-chamber "
        "bends (pressure steps held 0.3-1.5 s). "
        f"![]({s['figures']['fig4e']})")
    add("")
    add("| model | Bezier (Eq. 6): mean / p95 (mm) | interpolating cubic | Bezier, true dots | interpolating, true dots |")
    add("| --- | --- | --- | --- | --- |")
    for m, x in s["curves"].items():
        add(f"| {m} | " + " | ".join(f"{_mm(x[k]['mean_mm'])} / {_mm(x[k]['p95_mm'])}" for k in
                                    ("bezier", "interpolating", "bezier_true_markers", "interpolating_true_markers")) + " |")
    add("")
    add("The last two columns are the curves' own error: even through perfect dots, Eq. 6's Bezier passes through "
        "its end points only, so part of the backbone error is the curve's, not the CNN's.")
    add("")
    return "\n".join(L)
