"""Bending perception from embedded-camera frames: direction, markers and curve.

    from perception.inference import BendingPerception
    model = BendingPerception.load("default-B")        # or "default-A", "loop-A", or a path to model.pt
    out = model.predict(frame)                          # one 640x480 RGB uint8 frame, or (N, 480, 640, 3)
    out.direction, out.probabilities, out.markers_mm, out.curve_mm, out.plausible
    out.uncertainty_mm                                  # predicted error per marker (models with the head)
    BendingPerception.load("loop-AP").predict(frame, pressure_kpa=[60, 0, 0, 0])  # also reads the chamber pressures

Markers are in millimetres in the finger's base frame (x right, y down, z along the
finger: the embedded camera's optical frame), relative to the fixed reference dot --
the frame of the environments' `info["markers_true_mm"]`.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO, Callable

import numpy as np
import torch

from .checkpoint import CheckpointError, load_weights
from .curve import bezier_curve
from .files import resolve_shipped
from .directions import DIRECTIONS, MIRROR_LEFT_RIGHT, MIRROR_UP_DOWN, mirror_pressure
from .model import CHAMBERS, N_CHAMBERS, PRESSURE_SCALE_KPA, BendingNet
from .preprocess import CropScale, preprocessor

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
SHIPPED = ("default-A", "default-B", "loop-A", "loop-A2", "loop-AP", "loop-AP48k", "loop-AP72k", "loop-AP120k-bent",
           "loop-AP120k-slim", "every-level-A")
# How far beyond its training pressures a model that reads them accepts a pressure, as a
# share of that range (2 %: 2 kPa for 0-100 kPa): a sensor's rounding, not a regime change.
PRESSURE_SLACK = 0.02


@dataclass(frozen=True)
class PerceptionOutput:
    """What the CNN sees in a frame (batch-shaped when given a batch)."""

    direction: str | list[str]  # argmax of the probabilities
    probabilities: np.ndarray  # (N, 4) or (4,), softmax over up/down/left/right (Eq. 2)
    markers_mm: np.ndarray  # (N, 3, 3) or (3, 3): markers at 40, 70, 100 mm, base frame
    curve_mm: np.ndarray  # (N, n, 3) or (n, 3): Bezier curve (Eq. 6) from the reference dot to the tip
    # False where the output cannot describe the finger: non-finite values, or a marker
    # farther from the previous one (the base first) than the finger between them.
    plausible: bool | np.ndarray = True
    # (N, 3) or (3,): each marker's uncertainty, mm: the uncertainty head's predicted RMS
    # error, raised on frames unlike the training data (`forward_full`); NaN for models
    # trained without the head (the paper-scale models).
    uncertainty_mm: np.ndarray | None = None
    # (N,) or scalar: how far the frame's features lie from the training frames' (<= 1 for
    # 99 % of those); NaN without the head.
    novelty: np.ndarray | float | None = None


# Arc lengths between the reference dot and the markers (paper Fig. 2(d)), mm: no marker
# can be farther from its predecessor than this (plus a margin for the estimate's error).
SEGMENT_ARC_MM = np.array([40.0, 30.0, 30.0])
PLAUSIBILITY_MARGIN_MM = 5.0


# Frames a model with the uncertainty head cannot read: a novelty (the frame's features'
# Mahalanobis distance from the training frames', 1 = their 99th percentile) above this.
# Measured on loop-A (`python benchmarks/unreadable_frames.py`,
# benchmarks/results/unreadable_frames.json: 1,440 CNN views of random-step rollouts,
# nominal, randomised, dark and bright light, seeds 500000+): novelty at most 1.06, none
# flagged; the same views flagged (novelty above the limit, or blank) as BGR 88 %, GBR
# 77 %, BRG 99.7 %, grey 86 %, uniform noise 95 %, inverted, black or white 100 %.
# Mirrored frames are the mirrored finger's (tests/test_train_options.py) and are read
# (1 of 720 flagged).
NOVELTY_LIMIT = 1.5
# A frame with no structure (each channel's standard deviation over the frame below this,
# grey levels): a dead, covered or saturated camera. The darkest light's rendered views
# measure 2.3 at least (max over channels, as `blank` samples them;
# benchmarks/results/unreadable_frames.json, `spread_min`), a black or white frame 0.
BLANK_STD = 1.0


# The views `mirror_averaged` reads a frame in: (left-right, up-down) flips of the CNN's
# input. The finger is symmetric about both planes, so a mirrored view is the view of the
# mirrored pose (tests/test_train_options.py renders it), whose markers, mirrored back,
# are the frame's own.
MIRRORS = ((False, False), (True, False), (False, True), (True, True))

Forward = Callable[[Any, Any], tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]


def mirror_averaged(forward: Forward, x: Any, pressure_kpa: Any = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """`forward`'s outputs (probabilities (N, 4), markers (N, 3, 3) mm, uncertainty (N, 3)
    mm, novelty (N,)) averaged over each preprocessed frame (N, C, H, W) and its three
    mirror images (`MIRRORS`), each mapped back to the frame's own pose: markers' x
    negated for a left-right flip, y for an up-down flip, the direction probabilities and
    the chamber pressures permuted. Four readings of each frame whose errors partly
    cancel, for four times the CNN's work. The uncertainty is the mean of the four
    views' own (each is an estimate for one view, so it overstates the average's error),
    the novelty the mean of theirs.
    `forward` is `BendingPerception.forward_full` or `perception.runtime.OnnxCNN`, called
    once on the frames followed by their mirror images (one batch of 4N: one call's
    overhead instead of two), so a value it refuses is named by its own frame's index."""
    arr = x.numpy() if isinstance(x, torch.Tensor) else np.asarray(x)
    p = None if pressure_kpa is None else np.asarray(pressure_kpa, dtype=np.float64)
    if p is not None and p.shape == (N_CHAMBERS,) and arr.ndim == 4 and len(arr) == 1:
        p = p[None]
    if arr.ndim != 4 or (p is not None and p.shape != (len(arr), N_CHAMBERS)):
        forward(x, pressure_kpa)  # the frames alone: `forward` refuses them, naming their own shape
        raise ValueError(f"expected a preprocessed batch (N, C, H, W) and pressures (N, {N_CHAMBERS}) to mirror, "
                         f"got {arr.shape} and {None if p is None else p.shape}")
    n = len(arr)
    flips = MIRRORS[1:]
    # The mirror images are made in numpy, on this thread: torch ops here would run on
    # torch's thread pool, which the ONNX Runtime path leaves at one per core (spinning
    # threads on a process pinned to one core cost far more than the flips).
    views: Any = np.concatenate([arr] + [np.flip(arr, [d for d, f in ((3, h), (2, v)) if f]) for h, v in flips])
    if isinstance(x, torch.Tensor):
        views = torch.from_numpy(views)
    pv = None if p is None else np.concatenate([p] + [mirror_pressure(p, np.full(n, h), np.full(n, v)) for h, v in flips])
    try:
        probs_m, markers_m, unc_m, nov_m = forward(views, pv)
    except ValueError:
        forward(x, p)  # refused: the frames alone say it with their own shape and index
        raise
    outs = []
    for k, (h, v) in enumerate(MIRRORS):
        sl = slice(k * n, (k + 1) * n)
        probs, markers = probs_m[sl], np.array(markers_m[sl], copy=True)
        if h:
            markers[..., 0] *= -1
            probs = probs[:, MIRROR_LEFT_RIGHT[:4]]
        if v:
            markers[..., 1] *= -1
            probs = probs[:, MIRROR_UP_DOWN[:4]]
        outs.append((probs, markers, unc_m[sl], nov_m[sl]))
    return tuple(np.mean([o[i] for o in outs], axis=0).astype(outs[0][i].dtype) for i in range(4))  # type: ignore[return-value]


def mirror_average_default(metadata: dict[str, Any]) -> bool:
    """Whether a model (its metadata) is read mirror-averaged unless told otherwise
    (`mirror_averaged`): its `mirror_average`, set where that was measured in full
    (`loop-AP48k`, `loop-AP72k`, `loop-AP120k-bent`, `loop-AP120k-slim`: rollouts nominal and randomised, the closed loop); False otherwise."""
    return bool(metadata.get("mirror_average", False))


def blank(images: np.ndarray) -> np.ndarray:
    """(N,) True where a frame (N, H, W, 3) holds no structure (`BLANK_STD`), judged on
    every 8th row and column (a blank frame is blank there too; 64 times cheaper)."""
    arr = np.asarray(images)[:, ::8, ::8]
    flat = arr.reshape(len(arr), -1, arr.shape[-1]).astype(np.float32)
    return flat.std(axis=1).max(axis=1) < BLANK_STD


def plausible(markers_mm: np.ndarray, probabilities: np.ndarray, novelty: np.ndarray | None = None,
              images: np.ndarray | None = None) -> np.ndarray:
    """(N,) True where the markers could be the finger's: finite, and each within its arc
    length (+ PLAUSIBILITY_MARGIN_MM) of the previous marker; and, where given, the
    frame's `novelty` at most NOVELTY_LIMIT (NaN, a model without the head: not judged)
    and the frame (`images`) not `blank`."""
    m = np.asarray(markers_mm, dtype=np.float64)
    pts = np.concatenate([np.zeros((len(m), 1, 3)), m], axis=1)
    gaps = np.linalg.norm(np.diff(pts, axis=1), axis=-1)
    finite = np.isfinite(m).all(axis=(1, 2)) & np.isfinite(probabilities).all(axis=1)
    with np.errstate(invalid="ignore"):
        ok = finite & np.all(gaps <= SEGMENT_ARC_MM + PLAUSIBILITY_MARGIN_MM, axis=1)
    if novelty is not None:
        nov = np.asarray(novelty, dtype=np.float64).reshape(len(m))
        ok &= ~(nov > NOVELTY_LIMIT)  # NaN compares False: not judged
    if images is not None:
        ok &= ~blank(images)
    return ok


def resolve_weights(name_or_path: str | os.PathLike[str]) -> Path:
    """The .pt of a shipped name (`SHIPPED`) or of a path (file or run folder)."""
    return resolve_shipped(name_or_path, SHIPPED, WEIGHTS_DIR, "model.pt", CheckpointError, "weights")


class BendingPerception:
    """The paper's pipeline: preprocessing (method A or B), the multi-task CNN, the curve."""

    def __init__(self, net: BendingNet, metadata: dict[str, Any]) -> None:
        self.net = net.eval()
        self.metadata = metadata
        self.method: str = metadata["method"]
        self.marker_scale_mm = float(metadata["marker_scale_mm"])
        crop = CropScale(crop_px=tuple(metadata.get("crop_px", CropScale().crop_px)),
                         output_px=(int(metadata["input_hw"][1]), int(metadata["input_hw"][0])))
        self.preprocessor = preprocessor(self.method, crop, adaptive=bool(metadata.get("adaptive_colour", False)))

    @classmethod
    def load(cls, name_or_path: str | os.PathLike[str] = "default-B") -> BendingPerception:
        net, meta = load_weights(resolve_weights(name_or_path))
        return cls(net, meta)

    # ------------------------------------------------------------------ preprocessing
    def preprocess(self, images: np.ndarray) -> torch.Tensor:
        """(N, H, W, 3) uint8 frames (640x480, or already the 224x115 view) -> the CNN's input tensor."""
        method = self.preprocessor
        return torch.from_numpy(method.to_input(np.stack([method.compact(im) for im in images])))

    # ------------------------------------------------------------------ inference
    @property
    def has_uncertainty(self) -> bool:
        """True when the model predicts its own error (trained with the uncertainty head)."""
        return self.net.uncertainty_head is not None

    @property
    def mirror_average_default(self) -> bool:
        """Whether this model is read mirror-averaged unless told otherwise: `mirror_average_default`."""
        return mirror_average_default(self.metadata)

    @property
    def reads_pressure(self) -> bool:
        """True when the model reads the measured chamber pressures beside the frame
        (`loop-AP`): every forward and predict then needs them, in kPa."""
        return self.net.fusion is not None

    @property
    def pressure_range_kpa(self) -> tuple[float, float] | None:
        """The chamber pressures (kPa) a model that reads them was trained on (its
        metadata's `pressure_input.range_kpa`, else 0 to its scale, the recipes' 0-100 kPa);
        None for a frame-only model. `pressure_input` refuses pressures outside it."""
        if not self.reads_pressure:
            return None
        info = self.metadata.get("pressure_input", {})
        lo, hi = info.get("range_kpa", (0.0, info.get("scale_kpa", PRESSURE_SCALE_KPA)))
        return float(lo), float(hi)

    @property
    def pressure_limits_kpa(self) -> tuple[float, float] | None:
        """`pressure_range_kpa` widened by `PRESSURE_SLACK` of its width on each side: the
        pressures `pressure_input` accepts (None for a frame-only model)."""
        if self.pressure_range_kpa is None:
            return None
        lo, hi = self.pressure_range_kpa
        return lo - PRESSURE_SLACK * (hi - lo), hi + PRESSURE_SLACK * (hi - lo)

    def check_max_kpa(self, max_kpa: float, who: str, name: str = "") -> None:
        """Refuse a finger whose maximum pressure (kPa) this model could not read: above
        `pressure_limits_kpa` its pressures would be refused at the first high command, so
        the caller (`who`, naming the model as `name`) says so when it is made. Nothing for a
        frame-only model."""
        limits = self.pressure_limits_kpa
        if limits is not None and not float(max_kpa) <= limits[1]:
            lo, hi = self.pressure_range_kpa  # type: ignore[misc]
            raise ValueError(f"{who}: the finger's maximum pressure is {float(max_kpa):g} kPa, but the perception model "
                             f"{name or 'given'} was trained on {lo:g}-{hi:g} kPa; choose a model trained on the "
                             f"finger's range or keep max_pressure_kpa <= {hi:g}")

    def pressure_input(self, pressure_kpa: Any, n: int) -> torch.Tensor | None:
        """The network's pressure input for `n` frames from chamber pressures in kPa ((4,)
        for one frame, (n, 4) for a batch; up, down, left, right): None for a model that
        reads the frame alone (which refuses pressures rather than ignoring them)."""
        if not self.reads_pressure:
            if pressure_kpa is not None:
                raise ValueError("this model reads the frame alone; pressure_kpa must be None (a model such as "
                                 "'loop-AP' reads the chamber pressures)")
            return None
        if pressure_kpa is None:
            raise ValueError(f"this model reads the measured chamber pressures beside the frame: pass pressure_kpa, "
                             f"shape ({n}, {N_CHAMBERS}) or ({N_CHAMBERS},) for one frame, in kPa (up, down, left, right)")
        p = np.asarray(pressure_kpa, dtype=np.float64)
        if p.shape == (N_CHAMBERS,) and n == 1:
            p = p[None]
        if p.shape != (n, N_CHAMBERS) or not np.all(np.isfinite(p)):
            raise ValueError(f"pressure_kpa must be finite chamber pressures in kPa of shape ({n}, {N_CHAMBERS}), "
                             f"got {p.dtype} {p.shape}" + ("" if np.all(np.isfinite(p)) else " with non-finite values"))
        lo, hi = self.pressure_range_kpa  # type: ignore[misc]
        low, high = self.pressure_limits_kpa  # type: ignore[misc]
        outside = (p < low) | (p > high)
        if outside.any():
            i, j = np.argwhere(outside)[0]
            raise ValueError(f"pressure_kpa holds {p[i, j]:g} kPa ({CHAMBERS[j]} chamber, frame {i}), outside the "
                             f"{lo:g}-{hi:g} kPa this model was trained on: its markers would be an extrapolation. "
                             f"Pass gauge pressures in kPa (an env's obs['pressure'] is a fraction of its max_kpa)")
        return torch.from_numpy((p / PRESSURE_SCALE_KPA).astype(np.float32))

    def forward(self, x: torch.Tensor, pressure_kpa: Any = None) -> tuple[np.ndarray, np.ndarray]:
        """Probabilities (N, 4) and markers (N, 3, 3) in mm from a preprocessed batch
        (and, for a model that reads them, the chamber pressures (N, 4) in kPa)."""
        probs, markers, _ = self.forward_all(x, pressure_kpa)
        return probs, markers

    def forward_all(self, x: torch.Tensor, pressure_kpa: Any = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Probabilities (N, 4), markers (N, 3, 3) mm and each marker's uncertainty
        (N, 3) mm (NaN without an uncertainty head) from a preprocessed batch."""
        probs, markers, unc, _ = self.forward_full(x, pressure_kpa)
        return probs, markers, unc

    @torch.inference_mode()
    def forward_full(self, x: torch.Tensor, pressure_kpa: Any = None,
                     mirror_average: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """`forward_all` plus each frame's novelty (N,) (NaN without the head).
        `mirror_average`: read each frame and its three mirror images and average them
        (`mirror_averaged`: about a quarter less marker error on the environments'
        rollouts for four times the work).

        The uncertainty is the head's predicted RMS error plus, where the novelty exceeds
        1, (novelty - 1) times the marker's spread over the training frames (the error of
        a guess that read nothing from the frame): the head learnt how wrong the markers
        are on frames like the training frames and says nothing reliable about frames
        unlike them, whose features lie outside the training features' distribution
        (`BendingNet.novelty`). On 99 % of training frames it is the head's alone.
        """
        if mirror_average:
            return mirror_averaged(self.forward_full, x, pressure_kpa)
        h = self.net.features(x, self.pressure_input(pressure_kpa, len(x)))
        logits, markers, log_var = self.net.heads(h)
        n = len(markers)
        if log_var is None:
            unc, nov = np.full((n, 3), np.nan), np.full(n, np.nan)
        else:
            u, v = self.net.uncertainty(h, log_var)
            unc, nov = u.numpy().astype(np.float64) * self.marker_scale_mm, v.numpy().astype(np.float64)
        return torch.softmax(logits, dim=1).numpy(), markers.numpy() * self.marker_scale_mm, unc, nov

    def novelty_excess_mm(self, novelty: np.ndarray) -> np.ndarray:
        """What the novelty adds to each marker's uncertainty (N, 3) mm: (novelty - 1)
        times the marker's training spread where the novelty (N,) exceeds 1, else 0 (and
        0 for NaN, a model without the head). `forward_full`'s uncertainty is the head's
        RMS error plus this; a marker filter with its own error head adds this to its own."""
        nov = np.asarray(novelty, dtype=np.float64).reshape(-1)
        excess = np.clip(np.nan_to_num(nov - 1.0, nan=0.0), 0.0, None)
        spread = getattr(self.net, "marker_spread", None)
        if spread is None:
            return np.zeros((len(nov), 3))
        return excess[:, None] * spread.double().numpy()[None, :] * self.marker_scale_mm

    def predict(self, images: np.ndarray, curve_points: int = 50, resize: bool = False,
                pressure_kpa: Any = None, mirror_average: bool = False) -> PerceptionOutput:
        """Perceive one RGB uint8 frame (H, W, 3) or a batch (N, H, W, 3): 640x480 endoscope
        frames or the 224x115 CNN view. A model that reads the chamber pressures
        (`reads_pressure`, `loop-AP`) needs `pressure_kpa`, the measured pressures when
        the frame was taken ((4,) or (N, 4), kPa); the others refuse it. Frames of another size are refused unless `resize`
        scales them to 640x480 first (on purpose: a camera of another size or aspect is
        not the one the model was trained on). `plausible` flags outputs that cannot be
        the finger's and frames the model cannot read (`plausible()`: a blank frame, or
        features unlike the training frames' for a model with the uncertainty head).
        `mirror_average`: average each frame's reading with its three mirror images'
        (`mirror_averaged`; four times the CNN's work)."""
        arr = np.asarray(images)
        single = arr.ndim == 3
        if single:
            arr = arr[None]
        if arr.ndim != 4 or arr.shape[-1] != 3 or arr.dtype != np.uint8:
            raise ValueError(
                f"expected an RGB uint8 frame (H, W, 3) or a batch (N, H, W, 3), got {arr.dtype} {arr.shape}"
            )
        if len(arr) == 0:
            raise ValueError("expected at least one frame, got an empty batch of shape " + str(arr.shape))
        if resize:
            import cv2

            full = self.preprocessor.crop.full_px
            arr = np.stack([cv2.resize(im, tuple(full), interpolation=cv2.INTER_AREA) for im in arr])
        self.pressure_input(pressure_kpa, len(arr))  # refuse bad pressures before preprocessing the frames
        probs, markers, unc, nov = self.forward_full(self.preprocess(arr), pressure_kpa, mirror_average)
        points = np.concatenate([np.zeros((len(markers), 1, 3)), markers], axis=1)
        curve = bezier_curve(points, curve_points)
        names = [DIRECTIONS[i] for i in probs.argmax(axis=1)]
        ok = plausible(markers, probs, nov, arr)
        if single:
            return PerceptionOutput(names[0], probs[0], markers[0], curve[0], bool(ok[0]), unc[0], float(nov[0]))
        return PerceptionOutput(names, probs, markers, curve, ok, unc, nov)

    def export_onnx(self, path: str | os.PathLike[str] | BinaryIO) -> Path | BinaryIO:
        """Write the CNN (preprocessed input -> direction logits, markers in units of
        `marker_scale_mm`, and for a model with the uncertainty head each marker's
        predicted log squared error in units of `marker_scale_mm`^2, the frame's novelty
        and the combined uncertainty of `forward_full` in units of `marker_scale_mm`) as
        ONNX with a dynamic batch axis, to a file path (returned as a Path) or a binary
        file object (`perception.runtime.OnnxCNN` exports into memory)."""
        target: str | BinaryIO = path if hasattr(path, "write") else str(Path(path))  # type: ignore[arg-type]
        c = int(self.metadata["input_channels"])
        h, w = (int(v) for v in self.metadata["input_hw"])
        names = ["direction_logits", "markers"] + (["log_squared_error", "novelty", "uncertainty"] if self.has_uncertainty else [])
        module: torch.nn.Module = _AllHeads(self.net) if self.has_uncertainty else self.net
        # A model that reads the chamber pressures takes them as a second input, "pressure"
        # (N, 4) in units of perception.model.PRESSURE_SCALE_KPA.
        inputs = ["image"] + (["pressure"] if self.reads_pressure else [])
        example = (torch.zeros(1, c, h, w),) + ((torch.zeros(1, N_CHAMBERS),) if self.reads_pressure else ())
        with warnings.catch_warnings():
            # The TorchScript exporter (it needs the onnx package, not onnxscript); its
            # deprecation notice is not for users.
            warnings.simplefilter("ignore")
            torch.onnx.export(
                module, example, target, dynamo=False,
                input_names=inputs, output_names=names,
                dynamic_axes={**{n: {0: "batch"} for n in inputs}, **{n: {0: "batch"} for n in names}},
            )
        return Path(target) if isinstance(target, str) else target


class _AllHeads(torch.nn.Module):
    """The network with all three heads as outputs (for export)."""

    def __init__(self, net: BendingNet) -> None:
        super().__init__()
        self.net = net
        self.novelty_fitted = net.novelty_fitted  # fixed in the exported graph

    def forward(self, x: torch.Tensor, pressure: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        h = self.net.features(x, pressure)
        logits, markers, log_var = self.net.heads(h)
        assert log_var is not None
        uncertainty, novelty = self.net.uncertainty(h, log_var, self.novelty_fitted)  # units of marker_scale_mm
        return logits, markers, log_var, novelty, uncertainty
