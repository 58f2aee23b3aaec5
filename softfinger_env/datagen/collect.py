"""Collect perception datasets from the simulated finger, the way the paper did (§4.1):
record bending processes with the embedded and outer cameras and cut them frame by
frame. The format is perception.dataset's; this is only the simulation side.

Bending processes (sequences), in a fixed rotation so that any prefix of the dataset
has the same mix:

- "pure": one chamber ramps smoothly from 0 to a peak (70-100 % of P_max) and back,
  up, down, left and right in turn (the paper's four bending directions);
- "diagonal": two adjacent chambers ramp together;
- "mixed": the net bending command (right - left, down - up) follows a slow, smooth
  Lissajous-like curve over the whole workspace, starting from wherever it begins
  (the finger settled there first).

The paths are `softfinger_env.sim.paths`' (`RampPath`, `LissajousPath`), the same family
the environments' scripted targets use.

Every sequence is seeded from (seed, sequence index), so an interrupted collection
resumes with exactly the frames it would have made.
"""

from __future__ import annotations

import json
import math
import shutil
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from perception.dataset import DatasetError, finalize, load_dataset, make_row, row_markers
from perception.directions import direction_class
from perception.files import write_png
from perception.labels import LabelCalibration, MarkerExtractionError, extract_markers

from ..sim.config import LIGHTING_LEVELS, FingerConfig, LightingConfig, LightingRandomization
from ..sim.finger import SETTLE_S, STIFFNESS_SCALE_RANGE, FingerSim
from ..sim.paths import LissajousPath, PressurePath, RampPath, RandomWalkPath, StepPath, net_to_chambers
from ..sim.randomization import Randomization

KINDS = ("pure", "diagonal", "mixed")
_ROTATION = ["pure"] * 8 + ["diagonal"] * 3 + ["mixed"] * 9  # 40 / 15 / 45 %
_DIAGONALS = ((0, 2), (0, 3), (1, 2), (1, 3))  # up-left, up-right, down-left, down-right
# Mode "loop": what controllers make the finger do, under the disturbances they meet.
LOOP_KINDS = ("steps", "walk", "reach")
_LOOP_ROTATION = ["steps"] * 5 + ["walk"] * 3 + ["reach"] * 2  # 50 / 30 / 20 %
MODES = ("paper", "loop")


VARIED_LIGHTING = ("random", "every_level")


@dataclass(frozen=True)
class CollectConfig:
    """What to record. Defaults follow the paper: 2,200 samples, 10 % held out.

    `mode="paper"` records the paper's bending processes (module docstring). `mode="loop"`
    records what controllers make the finger do, for the perception in the loop: 3 s
    sequences of random step commands (the whole command square, its full-pressure
    corners, opposing chambers together), fast random walks and step-and-hold reaches,
    each under its own disturbances drawn from `softfinger_env.sim.randomization`'s
    defaults (payload 0-50 g, stiffness 0.7-1.3, a push with probability 0.5, every
    lighting level with LED, ambient, colour temperature and sensor noise drawn).
    """

    n_samples: int = 2200
    test_fraction: float = 0.1
    seed: int = 0
    # Paper mode: a level; "random": LED, ambient, colour temperature, noise drawn per
    # sequence around "common"; "every_level": the same draws around each level in turn
    # (dark, a_bit_dark, common, bright), for training that holds in every light.
    lighting: str = "common"
    # Paper mode keeps every 4th 30 Hz frame of a bending process: 18 frames per process,
    # 122 processes in 2,200 samples; fewer, nearly identical neighbours and more distinct
    # bends than keeping every frame, for the same number of samples. Loop mode keeps
    # every 2nd, so that transients (the valve's 50 ms, the 0.2 s bending mode) are seen.
    frame_stride: int | None = None
    ramp_s: float = 1.2  # a pure or diagonal ramp rises for ramp_s, then falls for ramp_s
    save_label_images: bool = False
    mode: str = "paper"
    sequence_s: float = 3.0  # loop mode: length of a sequence
    # Loop mode: the range each sequence's stiffness scale is drawn from; None keeps
    # Randomization's (0.7, 1.3). A softer finger bends further under the same command:
    # a Reach target on the 20 % softer finger has its tip less than 40 mm above the base
    # plane 37.5 % of the time (200 held-out seeds), a frame of the default collection 4.1 %,
    # one collected at (0.7, 0.9) 6.6 % (benchmarks/results/perception_0.24). Left out of the stored
    # config while None, so that datasets made before it still resume and compare equal.
    stiffness_scale: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        if not (self.sequence_s > 0 and math.isfinite(self.sequence_s)):
            raise ValueError(f"sequence_s must be > 0, got {self.sequence_s!r}")
        if not (isinstance(self.n_samples, int) and self.n_samples > 0):
            raise ValueError(f"n_samples must be a positive integer, got {self.n_samples!r}")
        if not (0.0 <= self.test_fraction < 1.0):
            raise ValueError(f"test_fraction must be in [0, 1), got {self.test_fraction!r}")
        if self.lighting not in (*LIGHTING_LEVELS, *VARIED_LIGHTING):
            raise ValueError(f"lighting must be one of {LIGHTING_LEVELS} or {VARIED_LIGHTING}, got {self.lighting!r}")
        if self.frame_stride is not None and not (isinstance(self.frame_stride, int) and self.frame_stride >= 1):
            raise ValueError(f"frame_stride must be an integer >= 1 or None (the mode's default), got {self.frame_stride!r}")
        if not (self.ramp_s > 0 and math.isfinite(self.ramp_s)):
            raise ValueError(f"ramp_s must be > 0, got {self.ramp_s!r}")
        if self.stiffness_scale is not None:
            if self.mode != "loop":
                raise ValueError(f"stiffness_scale is a loop-mode range (collect --stiffness LO HI applies to --mode loop; "
                                 f"the paper's finger is nominal), got {self.stiffness_scale!r} with mode={self.mode!r}")
            try:
                lo, hi = (float(v) for v in self.stiffness_scale)
            except (TypeError, ValueError):
                raise ValueError(f"stiffness_scale must be a range (lo, hi), got {self.stiffness_scale!r}") from None
            low, high = STIFFNESS_SCALE_RANGE  # the finger's, as Randomization checks it
            if not low <= lo <= hi <= high:  # False for NaN too
                raise ValueError(f"stiffness_scale must be a range (lo, hi) with {low} <= lo <= hi <= {high} "
                                 f"(collect --stiffness LO HI), got {(lo, hi)!r}")
            object.__setattr__(self, "stiffness_scale", (lo, hi))

    @property
    def stride(self) -> int:
        """The frame stride in effect: `frame_stride`, or the mode's default (paper 4, loop 2)."""
        if self.frame_stride is not None:
            return self.frame_stride
        return 4 if self.mode == "paper" else 2

    def to_dict(self) -> dict[str, Any]:
        """The config as stored beside a dataset, with the stride resolved (and without
        `stiffness_scale` while it is None: see the field)."""
        d = {**asdict(self), "frame_stride": self.stride}
        if d["stiffness_scale"] is None:
            del d["stiffness_scale"]
        return d

    def randomization(self) -> Randomization:
        """The disturbances loop-mode sequences are drawn from."""
        if self.stiffness_scale is None:
            return Randomization()
        return Randomization(stiffness_scale=self.stiffness_scale)

    def lighting_config(self) -> LightingConfig:
        if self.lighting in VARIED_LIGHTING:
            return LightingConfig(randomization=LightingRandomization())
        return LightingConfig(level=self.lighting)  # type: ignore[arg-type]


def sequence_plan(k: int, seed: int, max_kpa: float, ramp_s: float) -> tuple[str, PressurePath, np.random.Generator]:
    """Kind, pressure path and RNG of sequence k."""
    rng = np.random.default_rng([seed, k])
    kind = _ROTATION[k % len(_ROTATION)]
    if kind == "pure":
        n_pure_before = sum(1 for j in range(k) if _ROTATION[j % len(_ROTATION)] == "pure")
        path: PressurePath = RampPath((n_pure_before % 4,), rng.uniform(0.7, 1.0) * max_kpa, ramp_s)
    elif kind == "diagonal":
        pair = _DIAGONALS[int(rng.integers(4))]
        path = RampPath(pair, rng.uniform(0.5, 0.8) * max_kpa, ramp_s)
    else:
        path = LissajousPath(rng, max_kpa)
    return kind, path, rng


def loop_sequence_plan(k: int, seed: int, max_kpa: float, randomization: Randomization | None = None
                       ) -> tuple[str, PressurePath, np.random.Generator, dict[str, Any]]:
    """Kind, pressure path, RNG and disturbances (drawn from `randomization`, default
    `Randomization()`) of loop-mode sequence k."""
    rng = np.random.default_rng([seed, k, 1])  # the trailing 1 keeps loop draws apart from paper ones
    kind = _LOOP_ROTATION[k % len(_LOOP_ROTATION)]
    if kind == "steps":
        path: PressurePath = StepPath(rng, max_kpa)
    elif kind == "walk":
        path = RandomWalkPath(rng, max_kpa, speed=0.6)  # faster than Track's 0.25
    else:
        command = rng.uniform(0.0, max_kpa, 4) if rng.random() < 0.3 else net_to_chambers(rng.uniform(-1, 1, 2), max_kpa)
        path = _Hold(command)
    return kind, path, rng, (randomization or Randomization()).draw(rng)


class _Hold:
    def __init__(self, command: np.ndarray) -> None:
        self.command = command

    def __call__(self, t: float) -> np.ndarray:
        return self.command.copy()


def _apply_disturbances(sim: FingerSim, drawn: dict[str, Any] | None) -> None:
    """Payload, stiffness and light of a loop sequence (nominal for paper sequences)."""
    sim.set_tip_payload(0.0 if drawn is None else drawn["tip_payload_g"])
    sim.set_stiffness_scale(1.0 if drawn is None else drawn["stiffness_scale"])
    if drawn is not None and drawn["lighting_level"] is not None:
        sim.set_lighting(Randomization().lighting_config(drawn["lighting_level"], 0.0))


def iter_sequence(sim: FingerSim, k: int, cfg: CollectConfig, n_frames: int, start_index: int) -> Iterator[Sample]:
    """Simulate bending process k and yield its frames, cut at the camera rate."""
    drawn: dict[str, Any] | None = None
    if cfg.mode == "loop":
        kind, path, rng, drawn = loop_sequence_plan(k, cfg.seed, sim.max_pressure_kpa, cfg.randomization())
    else:
        kind, path, rng = sequence_plan(k, cfg.seed, sim.max_pressure_kpa, cfg.ramp_s)
    calibration = LabelCalibration.from_dict(sim.label_calibration())
    sim.reset(seed=int(rng.integers(2**31)))
    if cfg.mode == "loop" or sim.tip_payload_g or sim.stiffness_scale != 1.0:
        _apply_disturbances(sim, drawn)
    if cfg.mode == "paper" and cfg.lighting == "every_level":
        sim.set_lighting(Randomization().lighting_config(LIGHTING_LEVELS[k % len(LIGHTING_LEVELS)], 0.0))
    push = drawn["push"] if drawn is not None else None
    frame_steps = int(round(1.0 / (sim.config.embedded_camera.frame_rate_hz * sim.timestep_s)))
    rest = sim.tip_position_mm()
    p0 = path(0.0)
    if cfg.mode == "paper" and np.any(p0 > 0):  # start settled at the path's first command
        sim.settle_at(p0, SETTLE_S)
    for f in range(n_frames):
        for _ in range(cfg.stride):
            sim.set_pressure_command(np.clip(path(sim.time_s), 0.0, sim.max_pressure_kpa))
            if push is not None:
                on = push["start_s"] <= sim.time_s < push["start_s"] + push["duration_s"]
                sim.apply_tip_force([*push["force_n"], 0.0] if on else [0.0, 0.0, 0.0])
            sim.step(frame_steps)
        image = sim.render_embedded()
        labels = sim.render_labels()
        try:
            found = extract_markers(labels, calibration)[1:]
        except MarkerExtractionError:
            found = np.full((3, 3), np.nan)
        gt = sim.markers_mm()
        row = make_row(
            sample=start_index + f,
            split="test" if rng.random() < cfg.test_fraction else "train",
            sequence=k,
            frame=f,
            direction_index=direction_class(gt[3] - rest),
            markers_gt_mm=gt[1:] - gt[0],
            markers_label_mm=found,
            pressure_kpa=sim.pressure_kpa(),
            lighting=f"loop:{sim.lighting.level}" if cfg.mode == "loop" else (
                cfg.lighting if cfg.lighting not in VARIED_LIGHTING else f"{cfg.lighting}:{sim.lighting.level}"),
        )
        yield Sample(image, labels if cfg.save_label_images else None, row, kind)


@dataclass
class Sample:
    image: np.ndarray  # embedded 640x480 RGB
    label_images: dict[str, np.ndarray] | None
    row: dict[str, Any]  # the labels-table row
    kind: str


def simulate(cfg: CollectConfig | None = None, finger: FingerConfig | None = None) -> Iterator[Sample]:
    """All samples of a dataset, in memory, without writing anything."""
    cfg = cfg or CollectConfig()
    finger = (finger or FingerConfig()).replace(lighting=cfg.lighting_config())
    per_seq = frames_per_sequence(cfg, finger.embedded_camera.frame_rate_hz)
    with FingerSim(finger) as sim:
        for k in range(math.ceil(cfg.n_samples / per_seq)):
            start = k * per_seq
            yield from iter_sequence(sim, k, cfg, min(per_seq, cfg.n_samples - start), start)


def frames_per_sequence(cfg: CollectConfig, frame_rate_hz: float = 30.0) -> int:
    seconds = 2 * cfg.ramp_s if cfg.mode == "paper" else cfg.sequence_s
    return max(1, int(round(seconds * frame_rate_hz / cfg.stride)))


def _with_defaults(finger_config: Any) -> Any:
    """A stored finger config with the fields added since it was written at their
    defaults (a dataset of an older version still resumes and still counts as complete)."""
    try:
        return json.loads(json.dumps(FingerConfig.from_dict(finger_config).to_dict()))
    except (TypeError, ValueError):
        return finger_config


def collect(out_dir: str | Path, cfg: CollectConfig | None = None, finger: FingerConfig | None = None, progress: bool = True) -> Path:
    """Record a dataset into `out_dir`, resuming a partial one made with the same config."""
    cfg = cfg or CollectConfig()
    finger = (finger or FingerConfig()).replace(lighting=cfg.lighting_config())
    root = Path(out_dir)
    # As stored in JSON (tuples become lists), so that a stored config compares equal.
    meta = json.loads(json.dumps({"collect_config": cfg.to_dict(), "finger_config": finger.to_dict()}))
    if (root / "dataset.json").exists():
        existing = load_dataset(root)
        if existing.info.get("collect_config") != meta["collect_config"] or _with_defaults(existing.info.get("finger_config")) != meta["finger_config"]:
            raise DatasetError(f"{root} already holds a complete dataset made with another config; choose another --out")
        if progress:
            print(f"{root}: the dataset is already complete ({len(existing)} samples); nothing to do")
        return root
    partial = root / ".partial"
    partial.mkdir(parents=True, exist_ok=True)
    cfg_path = partial / "config.json"
    if cfg_path.exists():
        stored = json.loads(cfg_path.read_text())
        if {**stored, "finger_config": _with_defaults(stored.get("finger_config"))} != meta:
            raise DatasetError(
                f"{root} holds a partial dataset collected with another config; resume with the same options or use a new --out"
            )
    else:
        cfg_path.write_text(json.dumps(meta, indent=2))
    done_path = partial / "sequences.jsonl"
    rows: list[dict[str, Any]] = []
    done: set[int] = set()
    if done_path.exists():
        for line in done_path.read_text().splitlines():
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                break  # a line cut by a crash: that sequence is redone
            done.add(int(rec["sequence"]))
            rows.extend(rec["rows"])
    per_seq = frames_per_sequence(cfg, finger.embedded_camera.frame_rate_hz)
    n_seq = math.ceil(cfg.n_samples / per_seq)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.n_samples, initial=len(rows), unit="frame", desc=f"collect {root.name}")
    with FingerSim(finger) as sim, open(done_path, "a") as log:
        for k in range(n_seq):
            if k in done:
                continue
            start = k * per_seq
            n = min(per_seq, cfg.n_samples - start)
            seq_rows = []
            for sample in iter_sequence(sim, k, cfg, n, start):
                write_png(root / sample.row["image"], sample.image)
                for view, img in (sample.label_images or {}).items():
                    write_png(root / "label_images" / f"{sample.row['sample']:06d}_{view}.png", img)
                seq_rows.append(sample.row)
            log.write(json.dumps({"sequence": k, "rows": seq_rows}) + "\n")
            log.flush()
            rows.extend(seq_rows)
            if bar is not None:
                bar.update(n)
    if bar is not None:
        bar.close()
    rows.sort(key=lambda r: r["sample"])
    n_label_fail = sum(1 for r in rows if not np.all(np.isfinite(row_markers(r, "label"))))
    finalize(root, rows, {**meta, "notes": {"label_extraction_failures": n_label_fail}})
    shutil.rmtree(partial)
    return root
