"""`softfinger demo`: scripted target-curve tracking with the sensor in the loop, as a video.

The finger tracks two moving targets on `SoftFingerTrack-v0` -- the "star" (out to
the four directions, then the diagonals) and the tip "circle" -- observing itself only
through its embedded camera and the shipped perception CNN (`loop-AP120k-bent` by default), with
the scripted closed loop (`agents.scripted.ClosedLoopController`, look-ahead 3 steps,
the benchmark's Track setting), the open loop, or a trained SB3 policy
(`controller="sac-reach-perception"`, a run folder or a .zip).

    from agents.demo import DemoConfig, run_demo
    result = run_demo("runs/demo", DemoConfig())
    result.summary["segments"]         # mean / RMS tip error per segment and per leg

Each frame (1280x720) shows the outside view (`render_mode="rgb_array"`'s frame: the
finger on its 10 mm grid with the target, true and perceived curves), the embedded
camera's image and its method-B boundary image, the CNN's direction probabilities as
bars, the running tip error and the tip's path seen along the finger. The output
folder holds `demo.mp4`, `demo.gif` (a short excerpt), `frame.png` (one frame),
`steps.csv` (every step's errors), `summary.json` / `summary.md` and `config.json`,
each written atomically; `summary.json` is written last and marks the demo complete.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import cv2
import gymnasium as gym
import numpy as np

import softfinger_env  # noqa: F401  (registers the environments)
from perception.directions import DIRECTIONS
from perception.files import atomic_write_bytes, atomic_write_json, atomic_write_text, encode_png
from perception.preprocess import MethodB
from softfinger_env.envs.overlay import PERCEIVED_RGBA, TARGET_RGBA, TRUE_RGBA, rgb255

FRAME_W, FRAME_H = 1280, 720
OUTSIDE_W, OUTSIDE_H = 640, 480
SCRIPTED = ("closed-loop", "open-loop")
SEGMENTS = ("star", "circle")
ENV_ID = "SoftFingerTrack-v0"


@dataclass(frozen=True)
class DemoConfig:
    """What the demo runs. `controller`: "closed-loop" (the default), "open-loop", or a
    trained SB3 policy (a shipped name such as "sac-reach-perception", a run folder or a
    .zip). `weights`: the perception model in the loop (None: the environments' default,
    `loop-AP120k-bent`, or for a trained policy the model it was trained on). `segments`: Track trajectories in
    order, each one episode (10 s) unless `seconds` shortens them. `seed`: the first
    episode's seed (the next adds 1). `gif_seconds`: the GIF's length, taken from the start
    of each segment in equal parts; `gif_fps` its frame rate, at half the video's size.
    `perception_filter`: a marker filter over time on the CNN's readings (a shipped name
    such as "filter-AP120k-bent-1320", a filter.pt or train-filter folder; None: none, or
    for a trained policy the one it was trained with, and no other)."""

    controller: str = "closed-loop"
    weights: str | None = None
    segments: tuple[str, ...] = SEGMENTS
    seconds: float | None = None
    seed: int = 0
    fps: int = 30
    gif_seconds: float = 8.0
    gif_fps: int = 10
    table: str | None = None
    # Each frame read with its mirror images (None: as the perception model's metadata
    # says, or for a trained policy as it was trained); run_demo records the bool.
    mirror_average: bool | None = None
    perception_filter: str | None = None

    def __post_init__(self) -> None:
        from softfinger_env.envs.track import TRAJECTORIES

        object.__setattr__(self, "segments", tuple(self.segments))
        if not self.segments or any(s not in TRAJECTORIES for s in self.segments):
            raise ValueError(f"segments must be Track trajectories {sorted(TRAJECTORIES)}, got {list(self.segments)!r}")
        if len(set(self.segments)) != len(self.segments):
            raise ValueError(f"segments must not repeat (each is one summary row), got {list(self.segments)!r}")
        if self.seconds is not None and not (math.isfinite(self.seconds) and self.seconds > 0):
            raise ValueError(f"seconds must be a positive number of seconds per segment (or None: 10 s), got {self.seconds!r}")
        if self.mirror_average is not None and not isinstance(self.mirror_average, bool):
            raise ValueError(f"mirror_average must be True, False or None (the model's own default), got {self.mirror_average!r}")
        if self.perception_filter is not None and not isinstance(self.perception_filter, str):
            raise ValueError(f"perception_filter must be a filter's name or path (str) or None, got {self.perception_filter!r}")
        if not (isinstance(self.seed, int) and self.seed >= 0):
            raise ValueError(f"seed must be a non-negative integer, got {self.seed!r}")
        if not (isinstance(self.fps, int) and 1 <= self.fps <= 120):
            raise ValueError(f"fps must be an integer in [1, 120], got {self.fps!r}")
        if not (math.isfinite(self.gif_seconds) and self.gif_seconds >= 0):
            raise ValueError(f"gif_seconds must be >= 0 (0: no GIF), got {self.gif_seconds!r}")
        if not (isinstance(self.gif_fps, int) and 1 <= self.gif_fps <= 50):
            raise ValueError(f"gif_fps must be an integer in [1, 50], got {self.gif_fps!r}")

    def to_dict(self) -> dict[str, Any]:
        return {**dataclasses.asdict(self), "segments": list(self.segments)}


@dataclass
class DemoResult:
    out: Path
    summary: dict[str, Any]
    files: dict[str, Path] = field(default_factory=dict)


# ---------------------------------------------------------------------- controllers
def make_controller(name: str, table_path: str | os.PathLike[str] | None = None) -> tuple[Any, str]:
    """(a controller with SB3's predict(), its label) for "closed-loop", "open-loop" or an
    SB3 policy (`model.softfinger` then holds the env keywords and wrapper it was trained with)."""
    if name in SCRIPTED:
        from .benchmark import scripted_controller
        from .scripted import SteadyStateTable

        table = SteadyStateTable.cached(table_path)
        label = "closed loop (map + integral on the perceived markers)" if name == "closed-loop" else "open loop (calibrated map, never looks)"
        return scripted_controller(name.replace("-", "_"), table, ENV_ID), label
    from .training import load_agent

    model = load_agent(name)
    return model, f"{model.softfinger.get('algo', 'SB3').upper()} policy {Path(str(name)).name}"


# ---------------------------------------------------------------------- drawing
FONT = cv2.FONT_HERSHEY_SIMPLEX
INK = (30, 30, 30)
GREY = (120, 120, 120)
PAPER = (248, 248, 246)


def _text(img: np.ndarray, s: str, xy: tuple[int, int], scale: float = 0.5, colour: tuple[int, int, int] = INK,
          thick: int = 1) -> None:
    cv2.putText(img, s, xy, FONT, scale, colour, thick, cv2.LINE_AA)


def _fit(img: np.ndarray, w: int, h: int, nearest: bool = False) -> np.ndarray:
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_NEAREST if nearest else cv2.INTER_AREA)


def draw_bars(panel: np.ndarray, probs: np.ndarray, true_dir: str) -> None:
    """The CNN's softmax over the four directions, the true direction's bar outlined."""
    h, w = panel.shape[:2]
    _text(panel, "direction (CNN softmax)", (12, 22), 0.55)
    x0, bar_w, top = 80, w - 140, 44
    step = (h - top - 10) // len(DIRECTIONS)
    for k, (name, p) in enumerate(zip(DIRECTIONS, probs)):
        y = top + k * step
        _text(panel, name, (12, y + 20), 0.5)
        cv2.rectangle(panel, (x0, y + 4), (x0 + bar_w, y + step - 8), (225, 225, 225), -1)
        cv2.rectangle(panel, (x0, y + 4), (x0 + int(round(bar_w * float(p))), y + step - 8), rgb255(PERCEIVED_RGBA), -1)
        if name == true_dir:
            cv2.rectangle(panel, (x0 - 2, y + 2), (x0 + bar_w + 2, y + step - 6), rgb255(TRUE_RGBA), 2)
        _text(panel, f"{float(p):.2f}", (x0 + bar_w + 6, y + 20), 0.45)
    _text(panel, "outlined: true direction" if true_dir in DIRECTIONS else "true: at rest", (12, h - 6), 0.4, GREY)


class Composer:
    """Lays out one 1280x720 frame of the demo from the step's images and history."""

    def __init__(self, title: str, perception_label: str, total_s: float, segment_starts: Sequence[tuple[float, str]]):
        self.title, self.perception_label = title, perception_label
        self.total_s = total_s
        self.segment_starts = list(segment_starts)
        self.method_b = MethodB()

    def boundary(self, embedded: np.ndarray) -> np.ndarray:
        """Method B's 224x115 boundary image of the frame, white edges on black, RGB."""
        edges = self.method_b.boundary(embedded)
        return np.repeat((edges * 255)[..., None], 3, axis=2)

    def compose(self, outside: np.ndarray, embedded: np.ndarray, probs: np.ndarray, true_dir: str,
                hist: dict[str, list[Any]], stats: dict[str, Any]) -> np.ndarray:
        frame = np.empty((FRAME_H, FRAME_W, 3), np.uint8)
        frame[:] = PAPER
        frame[:OUTSIDE_H, :OUTSIDE_W] = outside
        _text(frame, self.title, (10, OUTSIDE_H - 12), 0.5, INK, 1)
        # Embedded camera and its boundary image.
        right = frame[:240, OUTSIDE_W:]
        right[24:240, 16:304] = _fit(embedded, 288, 216)  # 640x480 at 288x216, below its caption
        _text(right, "embedded camera (640x480)", (8, 17), 0.45)
        b = self.boundary(embedded)
        right[24:24 + 164, 320:640] = _fit(b, 320, 164, nearest=True)
        _text(right, "method B boundary (224x115)", (328, 17), 0.45)
        # One line, or two (model, then " + filter") where one would run past the frame's edge.
        label = f"perception: {self.perception_label}"
        if cv2.getTextSize(label, FONT, 0.42, 1)[0][0] > right.shape[1] - 336 and " + " in label:
            first, rest = label.split(" + ", 1)
            _text(right, first, (328, 204), 0.42, GREY)
            _text(right, f"+ {rest}", (328, 222), 0.42, GREY)
        else:
            _text(right, label, (328, 212), 0.42, GREY)
        # Bars and numbers.
        draw_bars(frame[240:480, OUTSIDE_W:OUTSIDE_W + 320], probs, true_dir)
        self._stats(frame[240:480, OUTSIDE_W + 320:], stats)
        self._error_plot(frame[480:720, :860], hist)
        self._tip_paths(frame[480:720, 860:], hist)
        cv2.line(frame, (OUTSIDE_W, 0), (OUTSIDE_W, 480), (200, 200, 200), 1)
        cv2.line(frame, (0, 480), (FRAME_W, 480), (200, 200, 200), 1)
        return frame

    def _stats(self, panel: np.ndarray, s: dict[str, Any]) -> None:
        rows = [
            ("segment", f"{s['segment']}" + (f" ({s['leg']})" if s.get("leg") else "")),
            ("time", f"{s['t']:.1f} s"),
            ("tip error", f"{s['tip_err']:.2f} mm"),
            ("  mean so far", f"{s['tip_mean']:.2f} mm"),
            ("  RMS so far", f"{s['tip_rms']:.2f} mm"),
            ("sensor tip error", f"{s['sensor_err']:.2f} mm"),
            ("  its own estimate", "n/a" if not np.isfinite(s["sensor_unc"]) else f"{s['sensor_unc']:.2f} mm"),
        ]
        _text(panel, "tracking", (10, 22), 0.55)
        for k, (a, v) in enumerate(rows):
            y = 50 + 26 * k
            _text(panel, a, (10, y), 0.48, GREY if a.startswith("  ") else INK)
            _text(panel, v, (190, y), 0.48)

    def _error_plot(self, panel: np.ndarray, hist: dict[str, list[Any]]) -> None:
        h, w = panel.shape[:2]
        x0, x1, y0, y1 = 56, w - 14, 30, h - 30
        t = np.asarray(hist["t"])
        series = [("tip error (true tip vs target)", np.asarray(hist["tip_err"]), TRUE_RGBA),
                  ("sensor's tip error (perceived vs true)", np.asarray(hist["sensor_err"]), PERCEIVED_RGBA)]
        top = max(5.0, float(np.ceil(max((np.max(v) for _, v, _ in series if len(v)), default=0.0))))
        _text(panel, "tip error over time (mm)", (10, 20), 0.5)
        step = next(st for st in (1, 2, 5, 10, 20, 50, 100, 200, 500) if top / st <= 6)
        top = step * math.ceil(top / step)
        for mm in np.arange(0, top + 1e-9, step):
            y = int(y1 - (y1 - y0) * mm / top)
            cv2.line(panel, (x0, y), (x1, y), (225, 225, 225), 1)
            _text(panel, f"{mm:.0f}", (18, y + 4), 0.4, GREY)
        for ts, name in self.segment_starts:
            x = int(x0 + (x1 - x0) * ts / self.total_s)
            cv2.line(panel, (x, y0), (x, y1), (180, 180, 180), 1)
            _text(panel, name, (x + 4, y0 + 12), 0.4, GREY)
        tick = 1.0 if self.total_s <= 12 else 2.0
        for ts in np.arange(0.0, self.total_s + 1e-9, tick):
            x = int(x0 + (x1 - x0) * ts / self.total_s)
            cv2.line(panel, (x, y1), (x, y1 + 4), GREY, 1)
            _text(panel, f"{ts:.0f}", (x - 4, y1 + 16), 0.35, GREY)
        _text(panel, "s", (x1 + 2, y1 + 16), 0.35, GREY)
        lx = 240
        for label, v, rgba in series:
            if len(v) > 1:
                px = x0 + (x1 - x0) * t / self.total_s
                py = y1 - (y1 - y0) * np.clip(v, 0, top) / top
                pts = np.round(np.stack([px, py], 1) * 16).astype(np.int32).reshape(-1, 1, 2)
                cv2.polylines(panel, [pts], False, rgb255(rgba), 2, cv2.LINE_AA, shift=4)
            cv2.line(panel, (lx, 16), (lx + 22, 16), rgb255(rgba), 3)
            _text(panel, label, (lx + 28, 20), 0.42)
            lx += 300

    def _tip_paths(self, panel: np.ndarray, hist: dict[str, list[Any]]) -> None:
        """The tip seen along the finger (base-frame x right, y down), last 3 s."""
        h, w = panel.shape[:2]
        _text(panel, "tip, seen along the finger (mm)", (10, 20), 0.5)
        cx, cy, r_px, r_mm = w // 2, (h + 20) // 2, (h - 50) // 2, 90.0
        for mm in (30, 60, 90):
            cv2.circle(panel, (cx, cy), int(r_px * mm / r_mm), (225, 225, 225), 1, cv2.LINE_AA)
            r = r_px * mm / r_mm / math.sqrt(2)
            _text(panel, f"{mm}", (cx + int(r) + 2, cy + int(r) + 10), 0.35, GREY)
        cv2.line(panel, (cx - r_px, cy), (cx + r_px, cy), (225, 225, 225), 1)
        cv2.line(panel, (cx, cy - r_px), (cx, cy + r_px), (225, 225, 225), 1)
        for name, (dx, dy) in {"up": (0, -1), "down": (0, 1), "left": (-1, 0), "right": (1, 0)}.items():
            _text(panel, name, (cx + int(dx * (r_px + 4)) - (18 if dx < 0 else 0) - (10 if dx == 0 else 0),
                                cy + int(dy * (r_px + 4)) + (10 if dy > 0 else 0)), 0.35, GREY)
        keep = 3 * int(round(1 / max(hist["dt"], 1e-6)))
        for key, rgba, width in (("tip_target", TARGET_RGBA, 3), ("tip_true", TRUE_RGBA, 4), ("tip_pred", PERCEIVED_RGBA, 2)):
            xy = np.asarray(hist[key][-keep:])
            if len(xy) > 1:
                pts = np.stack([cx + r_px * xy[:, 0] / r_mm, cy + r_px * xy[:, 1] / r_mm], 1)
                cv2.polylines(panel, [np.round(pts * 16).astype(np.int32).reshape(-1, 1, 2)], False,
                              rgb255(rgba), width, cv2.LINE_AA, shift=4)
            if len(xy):
                cv2.circle(panel, (int(cx + r_px * xy[-1, 0] / r_mm), int(cy + r_px * xy[-1, 1] / r_mm)), 4,
                           rgb255(rgba), -1, cv2.LINE_AA)


# ---------------------------------------------------------------------- the run
def _summarise(rows: list[dict[str, Any]], cfg: DemoConfig, label: str, wall_s: float) -> dict[str, Any]:
    def stats(sel: list[dict[str, Any]]) -> dict[str, float]:
        e = np.array([r["tip_error_mm"] for r in sel])
        s = np.array([r["sensor_tip_error_mm"] for r in sel])
        m = np.array([r["marker_error_mm"] for r in sel])
        return {"steps": len(sel), "tip_mean_mm": float(e.mean()), "tip_rms_mm": float(np.sqrt((e**2).mean())),
                "tip_max_mm": float(e.max()), "marker_mean_mm": float(m.mean()),
                "sensor_tip_mean_mm": float(s.mean())}

    segments = []
    for seg in dict.fromkeys(r["segment"] for r in rows):
        sel = [r for r in rows if r["segment"] == seg]
        entry: dict[str, Any] = {"segment": seg, **stats(sel)}
        legs = [leg for leg in dict.fromkeys(r["leg"] for r in sel) if leg]
        if legs:
            entry["legs"] = [{"leg": leg, **stats([r for r in sel if r["leg"] == leg])} for leg in legs]
        segments.append(entry)
    perception = cfg.weights if cfg.perception_filter is None else f"{cfg.weights} + filter {cfg.perception_filter}"
    return {"controller": cfg.controller, "controller_label": label, "perception": perception,
            "env_id": ENV_ID, "seeds": [cfg.seed + k for k in range(len(cfg.segments))],
            "all": stats(rows), "segments": segments, "wall_s": wall_s, "config": cfg.to_dict()}


def summary_markdown(summary: dict[str, Any]) -> str:
    lines = [f"# softfinger demo: {summary['controller_label']}, perception {summary['perception']}", "",
             "Tip error = true tip against the target's tip; sensor = the CNN's tip against the true tip.", "",
             "| segment | steps | tip mean (mm) | tip RMS (mm) | tip max (mm) | sensor tip mean (mm) |",
             "| --- | --- | --- | --- | --- | --- |"]

    def row(name: str, s: dict[str, Any]) -> str:
        return (f"| {name} | {s['steps']} | {s['tip_mean_mm']:.2f} | {s['tip_rms_mm']:.2f} | {s['tip_max_mm']:.2f} | "
                f"{s['sensor_tip_mean_mm']:.2f} |")

    for seg in summary["segments"]:
        lines.append(row(f"**{seg['segment']}**", seg))
        for leg in seg.get("legs", []):
            lines.append(row(f"{seg['segment']}: {leg['leg']}", leg))
    lines.append(row("**all**", summary["all"]))
    return "\n".join(lines) + "\n"


class _VideoWriter:
    """H.264 MP4 through imageio's ffmpeg plugin (the binary ships in imageio-ffmpeg's
    wheel), written to a temporary name and renamed once complete."""

    def __init__(self, path: Path, fps: int) -> None:
        import imageio.v2 as imageio

        self.path = path
        self.tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp.mp4")
        self.tmp.unlink(missing_ok=True)  # a link left under this name would have ffmpeg write through it
        self._w = imageio.get_writer(self.tmp, fps=fps, codec="libx264", quality=7, pixelformat="yuv420p",
                                     macro_block_size=16, ffmpeg_log_level="error")
        self.frames = 0

    def append(self, frame: np.ndarray) -> None:
        self._w.append_data(frame)
        self.frames += 1

    def finish(self) -> None:
        self._w.close()
        os.replace(self.tmp, self.path)

    def abort(self) -> None:
        try:
            self._w.close()
        finally:
            self.tmp.unlink(missing_ok=True)


def _encode_gif(path: Path, frames: list[np.ndarray], fps: int) -> None:
    import imageio.v3 as iio

    buf = io.BytesIO()
    iio.imwrite(buf, np.stack(frames), extension=".gif", duration=1000.0 / fps, loop=0)
    atomic_write_bytes(path, buf.getvalue())


def _under_earlier_default(prev: dict[str, Any], cfg: DemoConfig, asked: DemoConfig, out: Path) -> bool:
    """Whether a finished demo differs from `cfg` only by the perception model an earlier
    version used by default (and its mirror setting), neither named by the caller; if so,
    says so. A scripted demo's: a trained policy's model is its own, recorded."""
    from softfinger_env.envs.perceived import EARLIER_DEFAULT_PERCEPTION_MODELS, resolve_mirror_average

    model = prev.get("weights")
    if asked.weights is not None or model not in EARLIER_DEFAULT_PERCEPTION_MODELS or cfg.controller not in SCRIPTED:
        return False
    if asked.mirror_average is not None or prev.get("mirror_average") != resolve_mirror_average(str(model), None):
        return False
    if {**prev, "weights": cfg.weights, "mirror_average": cfg.mirror_average} != cfg.to_dict():
        return False
    print(f"{out}: finished demo made with {model}, an earlier version's default perception; today's default is "
          f"{cfg.weights} (run with --out <another folder> for it, or --weights {model} to name this one)",
          file=sys.stderr)
    return True


def run_demo(out: str | os.PathLike[str], config: DemoConfig | None = None, progress: bool = True) -> DemoResult:
    """Run the demo into `out` (created); a folder holding a finished demo of the same
    config is reported as complete, not run again; one of another config is refused."""
    cfg = config or DemoConfig()
    asked = cfg  # what the caller named, before today's defaults fill it in
    from perception.temporal import same_filter

    from .training import resolve_agent, trained_env_kwargs

    # A trained policy's env keywords (its metadata, without loading the policy).
    trained = trained_env_kwargs(resolve_agent(cfg.controller)[1]) if cfg.controller not in SCRIPTED else {}
    trained_filter = None if trained.get("perception_filter") is None else str(trained["perception_filter"])
    if cfg.controller not in SCRIPTED:
        # The filter a policy was trained with is part of its sensor, as its model is.
        if cfg.perception_filter is None:
            cfg = dataclasses.replace(cfg, perception_filter=trained_filter)
        elif not same_filter(cfg.perception_filter, trained_filter):
            raise ValueError(f"{cfg.controller} was trained with perception_filter {trained_filter!r}, not "
                             f"{cfg.perception_filter!r}; leave --filter out to run its own")
    if cfg.weights is None or cfg.mirror_average is None:
        # The env's default model and its mirror setting, or those a trained policy was trained on.
        from softfinger_env.envs.perceived import DEFAULT_PERCEPTION_MODEL, resolve_mirror_average

        if cfg.weights is None:
            cfg = dataclasses.replace(cfg, weights=trained.get("perception_model", DEFAULT_PERCEPTION_MODEL))
        if cfg.mirror_average is None:
            cfg = dataclasses.replace(cfg, mirror_average=resolve_mirror_average(
                cfg.weights, trained.get("perception_mirror_average")))
    out = Path(out)
    done = out / "summary.json"
    if done.is_file():
        prev = json.loads(done.read_text())
        # A demo before 0.27.0 recorded no filter: it ran a trained policy's own (from its
        # env keywords), a scripted loop none.
        prev_cfg = {"perception_filter": trained_filter, **(prev.get("config") or {})}
        if prev_cfg != cfg.to_dict() and not _under_earlier_default(prev_cfg, cfg, asked, out):
            raise ValueError(f"{out} holds a demo of another config ({prev.get('config')}); choose another --out")
        return DemoResult(out, prev, {k: out / v for k, v in prev.get("files", {}).items()})
    started = time.perf_counter()
    # Fail on a wrong name before anything is written.
    from perception.inference import resolve_weights

    resolve_weights(cfg.weights)
    if cfg.perception_filter is not None:
        from perception.temporal import MarkerFilter

        MarkerFilter.load(cfg.perception_filter).check_base(resolve_weights(cfg.weights), bool(cfg.mirror_average),
                                                            f"--filter {cfg.perception_filter!r}")
    if cfg.controller not in SCRIPTED:  # an SB3 policy: load it and check it fits the demo first
        controller, label = make_controller(cfg.controller)
        # The policy sees the env it was trained on, less the randomisation.
        meta = controller.softfinger
        from .training import trained_env_kwargs

        trained = trained_env_kwargs(meta)
        if trained.get("obs_mode", "perception") != "perception":
            raise ValueError(f"{cfg.controller} was trained on obs_mode={trained['obs_mode']!r}; the demo runs "
                             "the sensor in the loop (obs_mode='perception')")
        model_of = trained["perception_model"]  # trained_env_kwargs names it for the perceived observation
        if cfg.weights != model_of and resolve_weights(cfg.weights) != resolve_weights(model_of):
            raise ValueError(f"{cfg.controller} was trained on the perception model {model_of!r}, not {cfg.weights!r}; "
                             f"use --weights {model_of}")
        env_kwargs: dict[str, Any] = {**trained, "obs_mode": "perception", "perception_model": cfg.weights,
                                      "perception_mirror_average": cfg.mirror_average,
                                      "perception_filter": cfg.perception_filter}
        from .evaluation import wrapper_from_spec

        wrap = wrapper_from_spec(meta.get("env_wrapper"))
    else:
        env_kwargs, wrap = {"obs_mode": "perception", "perception_model": cfg.weights,
                            "perception_mirror_average": cfg.mirror_average,
                            "perception_filter": cfg.perception_filter}, None
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / "config.json", cfg.to_dict())
    if cfg.controller in SCRIPTED:
        table = cfg.table if cfg.table is not None else out / "steady_state_table.npz"
        controller, label = make_controller(cfg.controller, table)

    envs, steps = [], []
    for seg in cfg.segments:
        env = gym.make(ENV_ID, trajectory=seg, **env_kwargs)
        if wrap is not None:
            env = wrap(env)
        n = env.spec.max_episode_steps if cfg.seconds is None else int(round(cfg.seconds / env.unwrapped.control_dt_s))
        envs.append(env)
        steps.append(max(1, n))
    dt = float(envs[0].unwrapped.control_dt_s)
    starts, t0 = [], 0.0
    for seg, n in zip(cfg.segments, steps):
        starts.append((t0, seg))
        t0 += n * dt
    from perception.temporal import filter_label

    composer = Composer(f"softfinger | {label}", cfg.weights if cfg.perception_filter is None
                        else f"{cfg.weights} + {filter_label(cfg.perception_filter)}", t0, starts)
    hist: dict[str, Any] = {"t": [], "tip_err": [], "sensor_err": [], "tip_target": [], "tip_true": [], "tip_pred": [],
                            "dt": dt}
    rows: list[dict[str, Any]] = []
    files = {"video": out / "demo.mp4", "frame": out / "frame.png", "steps": out / "steps.csv",
             "summary_md": out / "summary.md", "summary_json": done}
    video = _VideoWriter(files["video"], cfg.fps)
    still: np.ndarray | None = None
    gif_frames: list[np.ndarray] = []
    gif_every = max(1, int(round(cfg.fps / cfg.gif_fps)))
    gif_per_segment = int(round(cfg.gif_seconds * cfg.fps / len(cfg.segments)))

    from tqdm.auto import tqdm

    bar = tqdm(total=sum(steps), desc="demo", unit="step", disable=not progress)
    t_global = 0.0
    try:
        for k, (seg, env, n) in enumerate(zip(cfg.segments, envs, steps)):
            obs, info = env.reset(seed=cfg.seed + k)
            u = env.unwrapped
            state, episode_start = None, np.ones(1, bool)
            seg_tip: list[float] = []  # this segment's tip errors, for the running mean and RMS
            for i in range(n):
                action, state = controller.predict(obs, state=state, episode_start=episode_start, deterministic=True)
                episode_start = np.zeros(1, bool)
                leg = u.path.leg(u.sim.time_s) if hasattr(u.path, "leg") else ""  # the leg this step's target is on
                obs, _, terminated, truncated, info = env.step(np.asarray(action, np.float32).reshape(env.action_space.shape))
                t_global += dt
                tip_true = info["markers_true_mm"][2]
                tip_pred = info["markers_pred_mm"][2]
                sensor = float(np.linalg.norm(tip_pred - tip_true))
                # A model without an uncertainty head (default-A, default-B) has no estimate: NaN, shown as n/a.
                unc = info.get("perception_uncertainty_mm")
                unc_tip = float(unc[2]) if unc is not None else float("nan")
                row = {"segment": seg, "leg": leg, "t_s": round(t_global, 4), "tip_error_mm": float(info["tip_error_mm"]),
                       "marker_error_mm": float(info["marker_error_mm"]), "sensor_tip_error_mm": sensor,
                       "sensor_tip_uncertainty_mm": unc_tip,
                       "direction_true": info["direction_true"], "direction_pred": info["direction_pred"]}
                rows.append(row)
                seg_tip.append(row["tip_error_mm"])
                hist["t"].append(t_global)
                hist["tip_err"].append(row["tip_error_mm"])
                hist["sensor_err"].append(sensor)
                hist["tip_target"].append(info["target_markers_mm"][2][:2].copy())
                hist["tip_true"].append(tip_true[:2].copy())
                hist["tip_pred"].append(tip_pred[:2].copy())
                stats = {"segment": seg, "leg": leg, "t": t_global, "tip_err": row["tip_error_mm"],
                         "tip_mean": float(np.mean(seg_tip)), "tip_rms": float(np.sqrt(np.mean(np.square(seg_tip)))),
                         "sensor_err": sensor, "sensor_unc": row["sensor_tip_uncertainty_mm"]}
                outside = u.render_outside(OUTSIDE_W, OUTSIDE_H, inset=False)
                frame = composer.compose(outside, u.render_embedded(), obs["direction_probs"], info["direction_true"],
                                         hist, stats)
                video.append(frame)
                if cfg.gif_seconds > 0 and i < gif_per_segment and i % gif_every == 0:
                    gif_frames.append(_fit(frame, FRAME_W // 2, FRAME_H // 2))
                if still is None or (seg == cfg.segments[-1] and i == n // 2):
                    still = frame  # the picture: halfway through the last segment
                bar.update(1)
                if terminated or truncated:
                    break
        video.finish()
    except BaseException:
        video.abort()
        raise
    finally:
        bar.close()
        for env in envs:
            env.close()
    wall_s = time.perf_counter() - started
    if gif_frames:
        files["gif"] = out / "demo.gif"
        _encode_gif(files["gif"], gif_frames, cfg.gif_fps)
    assert still is not None
    atomic_write_bytes(files["frame"], encode_png(still))
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=list(rows[0]))
    writer.writeheader()
    writer.writerows(rows)
    atomic_write_text(files["steps"], text.getvalue())
    summary = _summarise(rows, cfg, label, wall_s)
    summary["files"] = {k: v.name for k, v in files.items()}
    atomic_write_text(files["summary_md"], summary_markdown(summary))
    atomic_write_json(done, summary)  # last: marks the demo complete
    return DemoResult(out, summary, files)
