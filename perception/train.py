"""Training of the bending-perception CNN (paper §4.2), with checkpoints that resume.

    from perception.train import TrainConfig, train
    train("data/default", "runs/default-A", TrainConfig(method="A"))

Outputs in the run folder: `log.csv` (per-epoch losses and validation metrics),
`loss_curves.png`, `last.pt` (full training state, for resuming), and the final
weights `model.pt` (a state_dict) with `model.json` (metadata: method, input size,
normalisation, class names, dataset hash, metrics).
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Sequence, Union

import numpy as np
import torch

from .checkpoint import CheckpointError, save_weights
from .dataset import Dataset, concat_datasets, load_dataset
from .files import atomic_write_bytes, atomic_write_text, save_figure
from .directions import DIRECTIONS, MIRROR_LEFT_RIGHT, MIRROR_UP_DOWN, mirror_pressure
from .model import CHAMBERS, PRESSURE_SCALE_KPA, BendingNet, LossWeights, NetConfig, multitask_loss, prune_channels, uncertainty_loss
from .labels import MARKER_SCALE_MM
from .preprocess import Method, preprocessor

# How far off the finger's axis (mm, the tip marker's x-y distance in the base frame) a
# tip counts as bent far for TrainConfig.bent_weight: beyond it the camera at the base
# starts to lose sight of the yellow tip section (about two thirds of the rollouts' frames
# at 55-65 mm show none of it, every frame beyond 65 mm; `benchmarks/tip_visibility.py`).
BENT_TIP_OFF_AXIS_MM = 55.0


class TrainingDiverged(RuntimeError):
    """The loss became NaN or infinite: the run stops and saves nothing further."""


@dataclass(frozen=True)
class TrainConfig:
    """A training run. Defaults follow the paper where it says something (§4.2)."""

    method: str = "A"  # "A": scaled raw image; "B": boundary image
    label_source: str = "label_images"  # "label_images" (paper) or "ground_truth"
    # None: 100 for method A, 200 for method B, whose binary boundary input keeps
    # improving past 100 epochs (fresh-frame error 0.37 -> 0.31 mm; A is flat by then).
    epochs: int | None = None
    batch_size: int = 32
    learning_rate: float = 0.003  # paper: Adam, 0.003
    weight_decay: float = 0.01  # paper: regularisation weight 0.01 (decoupled, AdamW)
    loss: LossWeights = field(default_factory=LossWeights)  # paper scheme B: beta 10, 5, 3 (tip first); lambda 1
    net: NetConfig = field(default_factory=NetConfig)
    seed: int = 0
    num_threads: int = 0  # 0: torch's default
    # Train on the first `train_subset` training samples only (None: all): for measuring
    # error against dataset size on one dataset.
    train_subset: int | None = None
    # Also train the uncertainty head (NetConfig.uncertainty): a predicted error with each
    # prediction, learnt beside Eq. 5 without changing it.
    uncertainty: bool = False
    # Method A only: each training batch's light varied per frame (Augmentation), so that the
    # network sees every pose under many lights, not only the one its sequence was lit by.
    augment: bool = False
    # Method B only: the colour-region step adapts to each frame's brightness (MethodB.adaptive).
    adaptive_colour: bool = False
    # Both methods: each training frame mirrored left-right and up-down, each with
    # probability 1/2, its markers and direction mirrored with it (`mirror_batch`). The
    # finger, its chambers, light and cameras are symmetric about both planes: a frame of
    # the left/right-swapped pressures equals the flipped frame to 0.02 grey levels
    # (render check in tests/test_train_options.py), so every pose is also seen as its mirror images.
    mirror: bool = False
    # Start from these weights (a shipped name, a model.pt or a run folder) instead of a
    # fresh initialisation: fine-tuning. The network's shape must be the same.
    init_from: str | None = None
    # Learn the marker head from these weights' mirror-averaged reading of each training
    # frame (a shipped name, a model.pt or a run folder; `perception.inference.mirror_averaged`:
    # the frame and its three mirror images, four readings averaged) instead of from the
    # labels: one reading a frame that learns what four give. The labels still train the
    # direction head and the uncertainty head (the predicted error stays the error against
    # the labels), and validation is against the ground truth as always. The teacher must
    # read the same input (method, view, pressures). None: the labels (the paper's way).
    distill_from: str | None = None
    # Draw the training frames whose labelled tip lies at least BENT_TIP_OFF_AXIS_MM off the
    # finger's axis this many times as often as the others (each epoch the same number of
    # draws, with replacement; 1: every frame once an epoch, as before). There the camera
    # at the base loses sight of the tip section, and the nominal rollouts go there twice
    # as often as the loop collections (38 % of their frames against 19 % of
    # data_loop_s5..s8's; the randomised rollouts' 18 %).
    bent_weight: float = 1.0
    # With init_from: start from those weights' network narrowed to `net.channels`, each
    # convolution keeping its filters of the largest L1 norm (`perception.model.prune_channels`):
    # fine-tuning a cheaper CNN from a trained one instead of training it from scratch.
    prune: bool = False

    def __post_init__(self) -> None:
        if self.method not in ("A", "B"):
            raise ValueError(f"method must be 'A' or 'B', got {self.method!r}")
        if self.epochs is None:
            object.__setattr__(self, "epochs", 100 if self.method == "A" else 200)
        if self.label_source not in ("label_images", "ground_truth"):
            raise ValueError(f"label_source must be 'label_images' or 'ground_truth', got {self.label_source!r}")
        for name in ("epochs", "batch_size"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v > 0):
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        if not (self.learning_rate > 0 and self.weight_decay >= 0):
            raise ValueError(f"learning_rate must be > 0 and weight_decay >= 0, got {self.learning_rate!r}, {self.weight_decay!r}")
        if self.train_subset is not None and not (isinstance(self.train_subset, int) and self.train_subset > 0):
            raise ValueError(f"train_subset must be a positive integer or None, got {self.train_subset!r}")
        if self.adaptive_colour and self.method != "B":
            raise ValueError("adaptive_colour changes method B's colour regions: it applies to method B only")
        if self.init_from is not None and not (isinstance(self.init_from, str) and self.init_from):
            raise ValueError(f"init_from must be a shipped model name or a path, got {self.init_from!r}")
        if self.distill_from is not None and not (isinstance(self.distill_from, str) and self.distill_from):
            raise ValueError(f"distill_from must be a shipped model name or a path, got {self.distill_from!r}")
        if not (isinstance(self.bent_weight, (int, float)) and math.isfinite(self.bent_weight) and self.bent_weight > 0):
            raise ValueError(f"bent_weight must be a positive finite number, got {self.bent_weight!r}")
        if self.prune and self.init_from is None:
            raise ValueError("prune narrows the network of init_from: it needs init_from (the weights to prune)")
        if self.augment and self.method != "A":
            raise ValueError("augment varies the light of raw images: it applies to method A only (method B's input is binary)")
        want = 3 if self.method == "A" else 1
        if self.net.in_channels != want or self.net.uncertainty != self.uncertainty:
            object.__setattr__(self, "net", NetConfig(**{**asdict(self.net), "in_channels": want, "uncertainty": self.uncertainty}))

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def draw_probabilities(markers_mm: np.ndarray, bent_weight: float) -> np.ndarray | None:
    """Each training frame's chance to be drawn, from its labelled markers (N, 3, 3) mm:
    `bent_weight` times as high where the tip lies at least BENT_TIP_OFF_AXIS_MM off the
    axis (TrainConfig.bent_weight); None for a weight of 1 (every frame once an epoch)."""
    if bent_weight == 1.0:
        return None
    off_axis = np.linalg.norm(np.asarray(markers_mm)[:, 2, :2], axis=-1)
    w = np.where(off_axis >= BENT_TIP_OFF_AXIS_MM, float(bent_weight), 1.0)
    return w / w.sum()


def preprocess_all(ds: Dataset, method: Method, progress: bool = False, workers: int | None = None) -> np.ndarray:
    """Every image of `ds` in the method's compact form (A: (N, 115, 224, 3) uint8;
    B: (N, 115, 224) uint8 in {0, 1}), written into one array as they come. `workers`
    threads read and preprocess (None: one per CPU this process may run on; OpenCV
    releases the GIL while it decodes and resizes), so the result does not depend on it."""
    from concurrent.futures import ThreadPoolExecutor

    n = len(ds)
    if n == 0:
        raise ValueError(f"{ds.root}: no images to preprocess")
    first = method.compact(ds.load_image(0))
    out = np.empty((n, *first.shape), first.dtype)
    out[0] = first

    def one(i: int) -> None:
        out[i] = method.compact(ds.load_image(i))

    if workers is None:
        from .runtime import available_cpus

        workers = available_cpus()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n, initial=1, desc="preprocess", unit="img")
    with ThreadPoolExecutor(max_workers=max(1, int(workers))) as pool:
        for _ in pool.map(one, range(1, n)):
            if bar is not None:
                bar.update()
    if bar is not None:
        bar.close()
    return out


@dataclass(frozen=True)
class Augmentation:
    """Photometric variation of method-A training inputs, drawn per frame: a gain per
    colour channel (the LED's brightness and colour temperature), an offset (ambient
    light) and Gaussian sensor noise, clipped to [0, 1]. The ranges cover the
    environments' `LightingRandomization` around each lighting level."""

    channel_gain: tuple[float, float] = (0.7, 1.3)
    offset: tuple[float, float] = (0.0, 0.03)
    noise_std: tuple[float, float] = (0.0, 6.0 / 255.0)

    def __call__(self, x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """(N, 3, H, W) float32 in [0, 1] -> the same, varied."""
        n = len(x)
        gain = rng.uniform(*self.channel_gain, size=(n, 3, 1, 1)).astype(np.float32)
        offset = rng.uniform(*self.offset, size=(n, 1, 1, 1)).astype(np.float32)
        std = rng.uniform(*self.noise_std, size=(n, 1, 1, 1)).astype(np.float32)
        noise = rng.standard_normal(x.shape, dtype=np.float32) * std
        return np.clip(x * gain + offset + noise, 0.0, 1.0)


def mirror_batch(x: np.ndarray, markers: np.ndarray, directions: np.ndarray, flip_h: np.ndarray,
                 flip_v: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mirror the frames where `flip_h` (left-right: image columns reversed, marker x negated,
    left and right swapped) and `flip_v` (up-down: rows reversed, y negated, up and down
    swapped) are set. `x` is compact (N, H, W[, 3]); `markers` (N, 3, 3) in the base frame
    (x right, y down, as the camera sees it); `directions` (N,) indices. Returns copies."""
    x, markers, directions = x.copy(), np.array(markers, copy=True), np.array(directions, copy=True)
    flip_h, flip_v = np.asarray(flip_h, bool), np.asarray(flip_v, bool)
    if not (len(flip_h) == len(flip_v) == len(x) == len(markers) == len(directions)):
        raise ValueError(f"mirror_batch: {len(x)} frames, {len(markers)} markers, {len(directions)} directions, "
                         f"{len(flip_h)} and {len(flip_v)} flags: expected one of each per frame")
    x[flip_h] = x[flip_h][:, :, ::-1]
    x[flip_v] = x[flip_v][:, ::-1]
    markers = mirror_markers(markers, flip_h, flip_v)
    directions[flip_h] = MIRROR_LEFT_RIGHT[directions[flip_h]]
    directions[flip_v] = MIRROR_UP_DOWN[directions[flip_v]]
    return x, markers, directions


def mirror_markers(markers: np.ndarray, flip_h: np.ndarray, flip_v: np.ndarray) -> np.ndarray:
    """The markers (N, 3, 3) of the mirrored frames (`mirror_batch`): x negated where
    `flip_h`, y where `flip_v`. Returns a copy."""
    out = np.array(markers, copy=True)
    out[np.asarray(flip_h, bool), :, 0] *= -1
    out[np.asarray(flip_v, bool), :, 1] *= -1
    return out


def to_tensor(batch: np.ndarray, method: Method) -> torch.Tensor:
    """The CNN's input for a batch of compact arrays (paper §3.2 normalisation)."""
    return torch.from_numpy(method.to_input(batch))


def _pressure(p: np.ndarray | None, s: slice | np.ndarray) -> torch.Tensor | None:
    """Rows `s` of the pressure inputs (None for a network without the input)."""
    return None if p is None else torch.from_numpy(np.ascontiguousarray(p[s], dtype=np.float32))


def _metrics(net: BendingNet, x: np.ndarray, directions: np.ndarray, markers_mm: np.ndarray, method: Method, weights: LossWeights,
             pressure: np.ndarray | None = None) -> dict[str, float]:
    net.eval()
    logits_all, markers_all, log_var_all = [], [], []
    with torch.inference_mode():
        for s in range(0, len(x), 128):
            lg, mk, lv = net.forward_all(to_tensor(x[s : s + 128], method), _pressure(pressure, slice(s, s + 128)))
            logits_all.append(lg)
            markers_all.append(mk)
            if lv is not None:
                log_var_all.append(lv)
    logits = torch.cat(logits_all)
    pred = torch.cat(markers_all)
    target = torch.from_numpy(markers_mm / MARKER_SCALE_MM).float()
    d = torch.from_numpy(directions)
    _, terms = multitask_loss(logits, pred, d, target, weights)
    err = (pred - target).norm(dim=-1).numpy() * MARKER_SCALE_MM
    has = directions >= 0
    acc = float((logits.argmax(1).numpy()[has] == directions[has]).mean()) if has.any() else float("nan")
    out = {f"val_{k}": v for k, v in terms.items()}
    out.update(
        val_direction_accuracy=acc,
        val_marker_error_mm=float(err.mean()),
        val_marker_error_p95_mm=float(np.percentile(err, 95)),
        **{f"val_marker{i + 1}_error_mm": float(err[:, i].mean()) for i in range(3)},
    )
    if log_var_all:
        log_var = torch.cat(log_var_all)
        out["val_loss_uncertainty"] = float(uncertainty_loss(log_var, pred, target))
        # How well the predicted error ranks the actual one (Spearman, over all markers).
        predicted = torch.exp(0.5 * log_var).numpy().ravel()
        out["val_uncertainty_rank_corr"] = rank_correlation(predicted, err.ravel())
    return out


def _ranks(a: np.ndarray) -> np.ndarray:
    """Ranks from 0, ties sharing their mean rank."""
    a = np.asarray(a)
    _, inverse, counts = np.unique(a, return_inverse=True, return_counts=True)
    first = np.concatenate([[0], np.cumsum(counts)[:-1]])
    return (first + (counts - 1) / 2.0)[inverse.ravel()]


def rank_correlation(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman's rank correlation of two equally long arrays, ties at their mean rank
    (NaN for fewer than two values)."""
    ra, rb = _ranks(a), _ranks(b)
    return float(np.corrcoef(ra, rb)[0, 1]) if len(a) > 1 else float("nan")


def _plot(log_rows: list[dict[str, float]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = [r["epoch"] for r in log_rows]
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.6))
    ax[0].semilogy(ep, [r["loss"] for r in log_rows], label="train total (Eq. 5)")
    ax[0].semilogy(ep, [r["val_loss"] for r in log_rows], label="validation total")
    ax[0].semilogy(ep, [r["loss_classification"] for r in log_rows], label="train classification (Eq. 3)")
    ax[0].set_xlabel("epoch")
    ax[0].set_ylabel("loss")
    ax[0].legend(fontsize=8)
    for i in range(3):
        ax[1].semilogy(ep, [r[f"val_marker{i + 1}_error_mm"] for r in log_rows], label=f"marker {(40, 70, 100)[i]} mm")
    ax[1].set_xlabel("epoch")
    ax[1].set_ylabel("validation marker error (mm)")
    ax[1].legend(fontsize=8)
    save_figure(fig, path)


def _with_defaults(run_key: Any) -> Any:
    """A stored run key with the config keys added since it was written at their
    defaults (what the older code did), so that an older interrupted run resumes."""
    if not (isinstance(run_key, dict) and isinstance(run_key.get("train_config"), dict)):
        return run_key
    stored = run_key["train_config"]
    try:
        defaults = json.loads(json.dumps(TrainConfig(method=stored.get("method", "A")).to_dict()))
    except ValueError:
        return run_key
    merged = {**defaults, **stored}
    for nested in ("net", "loss"):
        if isinstance(stored.get(nested), dict):
            merged[nested] = {**defaults[nested], **stored[nested]}
    return {**run_key, "train_config": merged}


# The run key's hashes of the weights a run starts from or learns from.
_SOURCE_SHAS = ("init_from_sha256", "distill_from_sha256")


def _without_sources(run_key: Any) -> Any:
    """A run key without the hashes of the weights it started or learnt from: what can
    still be compared when those files are gone."""
    return {k: v for k, v in run_key.items() if k not in _SOURCE_SHAS} if isinstance(run_key, dict) else run_key


def _save_state(path: Path, state: dict[str, Any]) -> None:
    buf = io.BytesIO()
    torch.save(state, buf)
    atomic_write_bytes(path, buf.getvalue())


DataArg = Union[str, "os.PathLike[str]", Dataset]


def train(data: DataArg | Sequence[DataArg], out_dir: str | os.PathLike[str], cfg: TrainConfig | None = None,
          progress: bool = True) -> Path:
    """Train on a dataset, or on several as one (`perception.dataset.concat_datasets`: each
    keeps its own train/test split), resuming from `out_dir/last.pt` when it holds the same
    run. Returns model.pt's path."""
    cfg = cfg or TrainConfig()
    many = data if isinstance(data, (list, tuple)) else [data]
    ds = concat_datasets([d if isinstance(d, Dataset) else load_dataset(d) for d in many])
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if cfg.num_threads:
        torch.set_num_threads(cfg.num_threads)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)

    markers = ds.markers(cfg.label_source)
    usable = np.all(np.isfinite(markers.reshape(len(ds), -1)), axis=1)
    train_idx = np.flatnonzero((ds.split == "train") & usable)
    if cfg.train_subset is not None:
        if cfg.train_subset > len(train_idx):
            raise ValueError(f"train_subset {cfg.train_subset} exceeds the {len(train_idx)} usable training samples of {ds.root}")
        train_idx = train_idx[: cfg.train_subset]
    val_idx = np.flatnonzero(ds.split == "test")
    if len(train_idx) == 0 or len(val_idx) == 0:
        raise ValueError(f"{ds.root}: needs both train and test samples, has {len(train_idx)} and {len(val_idx)}")
    method = preprocessor(cfg.method, adaptive=cfg.adaptive_colour)
    y_dir = ds.direction_index
    y_mk = markers / MARKER_SCALE_MM
    # The pressure input (NetConfig.pressure_input): measured chamber pressures / PRESSURE_SCALE_KPA.
    y_p = None
    if cfg.net.pressure_input:
        bad = ~np.all(np.isfinite(ds.pressure_kpa[np.concatenate([train_idx, val_idx])]), axis=1)
        if bad.any():
            raise ValueError(f"{ds.root}: the network reads chamber pressures, but {int(bad.sum())} samples have none "
                             f"(NaN in the pressure columns); collect a dataset with pressures")
        y_p = (ds.pressure_kpa / PRESSURE_SCALE_KPA).astype(np.float32)

    draw_p = draw_probabilities(markers[train_idx], cfg.bent_weight)

    augment = Augmentation() if cfg.augment else None
    net = BendingNet(cfg.net)
    init_sha = teacher_sha = None
    # A weights file the run starts from or learns from that is gone: a finished run still
    # says so (below); any other run cannot go on without it.
    gone: CheckpointError | None = None
    try:
        if cfg.init_from is not None:
            net, init_sha = _initial_weights(cfg)
        # The teacher's file is hashed here (the run key holds it), its network loaded after
        # the finished-run check below.
        teacher_sha = None if cfg.distill_from is None else _file_sha256(cfg.distill_from)
    except CheckpointError as exc:
        gone = exc
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.learning_rate, weight_decay=cfg.weight_decay)
    steps_per_epoch = math.ceil(len(train_idx) / cfg.batch_size)
    total = cfg.epochs * steps_per_epoch
    warmup = min(200, total // 10)
    # Linear warm-up, then cosine decay to 1 % of the paper's rate: precise regression needs a small final step.
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: (s + 1) / warmup if s < warmup else 0.01 + 0.99 * 0.5 * (1 + math.cos(math.pi * (s - warmup) / max(1, total - warmup)))
    )
    run_key = json.loads(json.dumps({"train_config": cfg.to_dict(), "dataset_sha256": ds.sha256,
                                     **({"init_from_sha256": init_sha} if init_sha else {}),
                                     **({"distill_from_sha256": teacher_sha} if teacher_sha else {})}))
    log_rows: list[dict[str, float]] = []
    start_epoch = 0
    last = out / "last.pt"
    state = None
    if last.exists():
        try:
            state = torch.load(last, map_location="cpu", weights_only=True)
        except Exception as exc:  # truncated or not a checkpoint
            if gone is None:
                raise ValueError(f"{last} is damaged and cannot resume the run ({exc.__class__.__name__}); delete it to start over") from exc
    if gone is not None:
        # Only a finished run of this key (compared without the gone files' hashes) can go
        # on: it says it is finished below; any other run names the missing file.
        if not (state is not None and _without_sources(_with_defaults(state.get("run_key"))) == _without_sources(run_key)
                and int(state.get("epoch", 0)) >= cfg.epochs and (out / "model.pt").exists()):
            raise gone
        start_epoch = int(state["epoch"])
    elif state is not None:
        if _with_defaults(state.get("run_key")) != json.loads(json.dumps(run_key)):
            raise ValueError(f"{last} belongs to another run (config or dataset differ); use a new output folder")
        net.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        rng.bit_generator.state = state["numpy_rng"]
        torch.set_rng_state(state["torch_rng"])
        log_rows = state["log"]
        start_epoch = state["epoch"]

    if start_epoch >= cfg.epochs and (out / "model.pt").exists():
        if progress:
            print(f"{out}: training already finished ({cfg.epochs} epochs); nothing to do")
        return out / "model.pt"
    # The teacher's network, checked to read this run's input before the preprocessing.
    teacher = None if cfg.distill_from is None else _teacher(cfg, method)
    # After the checks above, so that a finished or mismatched run says so at once.
    x = preprocess_all(ds, method, progress=progress, workers=cfg.num_threads or None)
    # The marker head's targets (units of l): the labels, or the teacher's reading of each
    # training frame (recomputed when a run resumes; the loss terms logged for the markers
    # are then against them).
    y_fit = y_mk
    if teacher is not None:
        y_fit = _teacher_markers(teacher, str(cfg.distill_from), x, train_idx, y_mk, method, ds.pressure_kpa, progress)
        del teacher
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.epochs, initial=start_epoch, unit="epoch", desc=f"train {cfg.method}")
    t0 = time.perf_counter()
    for epoch in range(start_epoch, cfg.epochs):
        net.train()
        order = rng.permutation(train_idx) if draw_p is None else rng.choice(train_idx, size=len(train_idx), p=draw_p)
        sums: dict[str, float] = {}
        for s in range(0, len(order), cfg.batch_size):
            b = order[s : s + cfg.batch_size]
            xc, mk, dr = x[b], y_mk[b], y_dir[b]
            pb = None if y_p is None else y_p[b]
            fit = y_fit[b]  # the marker head's targets: the labels mk, or the teacher's
            if cfg.mirror:
                fh, fv = rng.random(len(b)) < 0.5, rng.random(len(b)) < 0.5
                xc, mk, dr = mirror_batch(xc, mk, dr, fh, fv)
                fit = mirror_markers(fit, fh, fv)
                pb = None if pb is None else mirror_pressure(pb, fh, fv)
            xb = method.to_input(xc)
            if augment is not None:
                xb = augment(xb, rng)
            logits, pred, log_var = net.forward_all(torch.from_numpy(xb), None if pb is None else torch.from_numpy(pb))
            target = torch.from_numpy(mk).float()
            loss, terms = multitask_loss(logits, pred, torch.from_numpy(dr), torch.from_numpy(fit).float(), cfg.loss)
            if log_var is not None:  # its gradient reaches the uncertainty head only
                u = uncertainty_loss(log_var, pred, target)
                loss = loss + u
                terms["loss_uncertainty"] = float(u.detach())
            if not bool(torch.isfinite(loss)):
                raise TrainingDiverged(
                    f"the loss became {float(loss.detach())} at epoch {epoch + 1}, step {s // cfg.batch_size + 1} "
                    f"(learning rate {cfg.learning_rate}); nothing was saved for this epoch. Lower --lr and "
                    f"train into a new --out (or delete {last})"
                )
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            for k, v in terms.items():
                sums[k] = sums.get(k, 0.0) + v * len(b)
        row: dict[str, float] = {"epoch": epoch + 1, "lr": sched.get_last_lr()[0]}
        row.update({k: v / len(order) for k, v in sums.items()})
        row.update(_metrics(net, x[val_idx], y_dir[val_idx], ds.markers_gt_mm[val_idx], method, cfg.loss,
                            None if y_p is None else y_p[val_idx]))
        log_rows.append(row)
        _save_state(
            last,
            {
                "run_key": run_key,
                "model": net.state_dict(),
                "optimizer": opt.state_dict(),
                "scheduler": sched.state_dict(),
                "numpy_rng": rng.bit_generator.state,
                "torch_rng": torch.get_rng_state(),
                "log": log_rows,
                "epoch": epoch + 1,
            },
        )
        _write_log(out / "log.csv", log_rows)
        if bar is not None:
            bar.set_postfix(loss=f"{row['loss']:.4f}", err_mm=f"{row['val_marker_error_mm']:.3f}", acc=f"{row['val_direction_accuracy']:.3f}")
            bar.update(1)
    if bar is not None:
        bar.close()
    novelty = {}
    if net.uncertainty_head is not None:
        novelty = _fit_novelty(net, x[train_idx], y_mk[train_idx], x[val_idx], method,
                               None if y_p is None else y_p[train_idx], None if y_p is None else y_p[val_idx])
    _plot(log_rows, out / "loss_curves.png")
    final = log_rows[-1]
    metadata = {
        "method": cfg.method,
        "adaptive_colour": cfg.adaptive_colour,
        "input_channels": cfg.net.in_channels,
        "input_hw": list(cfg.net.input_hw),
        "crop_px": list(method.crop.crop_px),
        "normalisation": method.normalisation,
        "marker_scale_mm": MARKER_SCALE_MM,
        **({"pressure_input": {"chambers": list(CHAMBERS), "scale_kpa": PRESSURE_SCALE_KPA, "measured": True,
                               # What BendingPerception.pressure_range_kpa accepts.
                               "range_kpa": _pressure_range_kpa(ds, train_idx)}}
           if cfg.net.pressure_input else {}),
        "marker_arclengths_mm": [40.0, 70.0, 100.0],
        "class_names": list(DIRECTIONS),
        "frame": "base frame: x right, y down, z along the finger (embedded camera's optical frame), mm",
        "net_config": cfg.net.as_dict(),
        "train_config": cfg.to_dict(),
        "dataset_sha256": ds.sha256,
        "dataset_collect_config": ds.info.get("collect_config"),  # a list, one per part, for several datasets
        **({"dataset_parts": [{k: p[k] for k in ("sha256", "n_samples")} for p in ds.info["parts"]]} if "parts" in ds.info else {}),
        **({"init_from_sha256": init_sha} if init_sha else {}),
        **({"distill_from_sha256": teacher_sha} if teacher_sha else {}),
        "validation_metrics": {k: v for k, v in final.items() if k.startswith("val_")},
        **({"novelty": novelty} if novelty else {}),
        "train_seconds_this_session": round(time.perf_counter() - t0, 1),
        "torch_version": torch.__version__,
    }
    return save_weights(net, metadata, out / "model.pt")


def _pressure_range_kpa(ds: Dataset, idx: np.ndarray) -> list[float]:
    """The chamber pressures (kPa) a pressure-reading model is trained for: from 0 (or the
    lowest training pressure) to the highest of the training pressures and of the maximum
    pressure of the finger(s) the data was collected on (`dataset.json`'s finger_config),
    so that a model trained on a 120 kPa finger reads 120 kPa and one trained on the 0-100
    kPa finger refuses more."""
    p = ds.pressure_kpa[idx]
    fingers = ds.info.get("finger_configs") or [ds.info.get("finger_config")]
    limits = [float(f["chambers"]["max_pressure_kpa"]) for f in fingers
              if isinstance(f, dict) and isinstance(f.get("chambers"), dict) and "max_pressure_kpa" in f["chambers"]]
    return [float(min(0.0, p.min())), float(max([float(p.max()), *limits]))]


def _initial_weights(cfg: TrainConfig) -> tuple[BendingNet, str]:
    """The network of `cfg.init_from` (checked to be the shape `cfg` trains) and the sha256 of its file."""
    from .checkpoint import load_weights
    from .inference import resolve_weights

    path = resolve_weights(str(cfg.init_from))
    net, meta = load_weights(path)
    adaptive = bool(meta.get("adaptive_colour", False))
    if cfg.net.pressure_input and not net.config.pressure_input:
        # A frame-only network fine-tuned into one that also reads the pressures: its
        # weights, and a fusion layer that starts by ignoring them (BendingNet.init_pressure_fusion).
        fused = BendingNet(replace(net.config, pressure_input=True))
        missing, unexpected = fused.load_state_dict(net.state_dict(), strict=False)
        if unexpected or any(not k.startswith("fusion.") for k in missing):
            raise ValueError(f"init_from {cfg.init_from!r}: cannot add the pressure input (missing {missing}, unexpected {unexpected})")
        net = fused
    if cfg.prune:
        if tuple(cfg.net.channels) == tuple(net.config.channels):
            raise ValueError(f"prune: the run's channels {list(cfg.net.channels)} are init_from {cfg.init_from!r}'s own, "
                             "so nothing would be pruned; give narrower ones (--channels)")
        try:
            net = prune_channels(net, cfg.net.channels)
        except ValueError as exc:
            raise ValueError(f"prune: cannot narrow init_from {cfg.init_from!r} to the run's channels: {exc}") from exc
    if meta.get("method") != cfg.method or net.config.as_dict() != cfg.net.as_dict() or adaptive != cfg.adaptive_colour:
        raise ValueError(f"init_from {cfg.init_from!r} is a method-{meta.get('method')} network of {net.config.as_dict()} "
                         f"(adaptive_colour {adaptive}); this run trains method {cfg.method} with {cfg.net.as_dict()} "
                         f"(adaptive_colour {cfg.adaptive_colour})")
    return net, _file_sha256(str(path))


def _file_sha256(weights: str) -> str:
    """The sha256 of a weights file (a shipped name, a model.pt or a run folder)."""
    import hashlib

    from .inference import resolve_weights

    return hashlib.sha256(resolve_weights(weights).read_bytes()).hexdigest()


def _teacher(cfg: TrainConfig, method: Method) -> Any:
    """The `distill_from` model, checked to read what this run's network reads."""
    from .inference import BendingPerception

    teacher = BendingPerception.load(str(cfg.distill_from))
    meta = teacher.metadata
    reads = (meta.get("method"), tuple(meta.get("input_hw", ())), tuple(meta.get("crop_px", ())),
             bool(meta.get("adaptive_colour", False)), teacher.reads_pressure)
    want = (cfg.method, tuple(cfg.net.input_hw), tuple(method.crop.crop_px), cfg.adaptive_colour, cfg.net.pressure_input)
    if reads != want:
        raise ValueError(f"distill_from {cfg.distill_from!r} reads (method, view, crop, adaptive colour, pressures) = {reads}; "
                         f"this run trains a network that reads {want}: the teacher must read the same input")
    return teacher


def _teacher_markers(teacher: Any, name: str, x: np.ndarray, idx: np.ndarray, labels: np.ndarray, method: Method,
                     pressure_kpa: np.ndarray, progress: bool) -> np.ndarray:
    """The labels (N, 3, 3, units of l) with the frames `idx` replaced by the teacher's
    mirror-averaged markers on them (the frames as preprocessed, before any augmentation)."""
    out = np.array(labels, dtype=np.float64, copy=True)
    chunks = range(0, len(idx), 64)
    if progress:
        from tqdm import tqdm

        chunks = tqdm(chunks, unit="batch", desc="teacher")
    for s in chunks:
        b = idx[s : s + 64]
        p = pressure_kpa[b] if teacher.reads_pressure else None
        out[b] = teacher.forward_full(to_tensor(x[b], method), p, mirror_average=True)[1] / MARKER_SCALE_MM
    if not np.all(np.isfinite(out[idx])):
        raise ValueError(f"distill_from {name!r}: the teacher's markers are not finite on "
                         f"{int((~np.isfinite(out[idx])).any(axis=(1, 2)).sum())} training frames")
    return out


def _features(net: BendingNet, x: np.ndarray, method: Method, pressure: np.ndarray | None = None) -> torch.Tensor:
    net.eval()
    with torch.inference_mode():
        return torch.cat([net.features(to_tensor(x[s : s + 256], method), _pressure(pressure, slice(s, s + 256)))
                          for s in range(0, len(x), 256)])


def _fit_novelty(net: BendingNet, x_train: np.ndarray, markers_train: np.ndarray, x_val: np.ndarray,
                 method: Method, p_train: np.ndarray | None = None, p_val: np.ndarray | None = None) -> dict[str, float]:
    """Fit the novelty model on the training frames' features and markers (units of l);
    how it reads the validation frames."""
    net.fit_novelty(_features(net, x_train, method, p_train), torch.from_numpy(np.asarray(markers_train)))
    with torch.inference_mode():
        val = net.novelty(_features(net, x_val, method, p_val)).numpy()
    return {"fitted_on_train_samples": int(len(x_train)), "val_median": float(np.median(val)),
            "val_fraction_above_1": float((val > 1).mean())}


def _write_log(path: Path, rows: list[dict[str, float]]) -> None:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(rows[0].keys()), lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    atomic_write_text(path, buf.getvalue())
