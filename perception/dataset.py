"""The on-disk dataset format: embedded-camera images plus a labels table.

Layout of a dataset folder (format "softfinger-dataset", version 1)::

    dataset.json          written last: its presence means the dataset is complete.
                          {"format", "version", "n_samples", "columns", "sha256",
                           "finger_config", "collect_config", "notes"}
    labels.csv            one row per sample, columns below
    images/000123.png     the embedded camera's frame (RGB, 640x480 for simulated data)
    label_images/000123_side.png, 000123_front.png   optional outer-camera frames
    .partial/             only while collecting: rows of finished sequences, for resuming

Columns of labels.csv:

    sample, image, split (train|test), sequence, frame,
    direction (up|down|left|right|none), direction_index (0-3, -1 for none),
    gt_m{1,2,3}{x,y,z}      markers from the simulator, mm, base frame (NaN for real data)
    label_m{1,2,3}{x,y,z}   markers extracted from the label images, mm (NaN if not found)
    pressure_{up,down,left,right}_kpa   (NaN if unknown)
    lighting

Markers m1, m2, m3 are the dots at 40, 70 and 100 mm relative to the fixed reference
dot (paper Eq. 1 with a scale of 1 mm). Every file is written to a temporary name and
renamed, so a crash never leaves a half-written file under a final name.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from .directions import direction_name
from .files import atomic_write_text, check_format, read_json, read_png

FORMAT = "softfinger-dataset"
VERSION = 1
MARKER_AXES = [f"m{i}{a}" for i in (1, 2, 3) for a in "xyz"]
GT_COLUMNS = [f"gt_{c}" for c in MARKER_AXES]
LABEL_COLUMNS = [f"label_{c}" for c in MARKER_AXES]
PRESSURE_COLUMNS = [f"pressure_{c}_kpa" for c in ("up", "down", "left", "right")]
COLUMNS = (
    ["sample", "image", "split", "sequence", "frame", "direction", "direction_index"]
    + GT_COLUMNS
    + LABEL_COLUMNS
    + PRESSURE_COLUMNS
    + ["lighting"]
)


class DatasetError(ValueError):
    """A dataset folder is incomplete, of another format, or has a bad file."""


def read_image(path: Path) -> np.ndarray:
    img = read_png(path)
    if img is None:
        raise DatasetError(f"cannot read image {path}: missing or not an image")
    return img


def make_row(
    sample: int,
    split: str,
    sequence: int,
    frame: int,
    direction_index: int,
    markers_gt_mm: np.ndarray | None,
    markers_label_mm: np.ndarray,
    pressure_kpa: np.ndarray | None,
    lighting: str,
) -> dict[str, Any]:
    """One labels-table row; None (unknown, as for real recordings) is stored as NaN."""
    nan9, nan4 = np.full(9, np.nan), np.full(4, np.nan)
    gt = nan9 if markers_gt_mm is None else np.asarray(markers_gt_mm, dtype=np.float64).reshape(9)
    found = np.asarray(markers_label_mm, dtype=np.float64).reshape(9)
    pressure = nan4 if pressure_kpa is None else np.asarray(pressure_kpa, dtype=np.float64).reshape(4)
    row: dict[str, Any] = {
        "sample": sample,
        "image": f"images/{sample:06d}.png",
        "split": split,
        "sequence": sequence,
        "frame": frame,
        "direction": direction_name(direction_index),
        "direction_index": direction_index,
        "lighting": lighting,
    }
    row.update({c: float(v) for c, v in zip(GT_COLUMNS, gt)})
    row.update({c: float(v) for c, v in zip(LABEL_COLUMNS, found)})
    row.update({c: float(v) for c, v in zip(PRESSURE_COLUMNS, pressure)})
    return row


def row_markers(row: Mapping[str, Any], source: str = "gt") -> np.ndarray:
    """The (3, 3) markers of a row: "gt" (simulator) or "label" (found in the label images)."""
    cols = {"gt": GT_COLUMNS, "label": LABEL_COLUMNS}[source]
    return np.array([float(row[c]) for c in cols]).reshape(3, 3)


def rows_to_csv(rows: Iterable[Mapping[str, Any]]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=COLUMNS, lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: _fmt(r[k]) for k in COLUMNS})
    return buf.getvalue()


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return "nan" if not np.isfinite(v) else f"{v:.6f}"
    return str(v)


def finalize(root: Path, rows: Sequence[Mapping[str, Any]], meta: Mapping[str, Any]) -> dict[str, Any]:
    """Write labels.csv, then dataset.json (which marks the dataset complete)."""
    text = rows_to_csv(rows)
    atomic_write_text(root / "labels.csv", text)
    info = {
        "format": FORMAT,
        "version": VERSION,
        "n_samples": len(rows),
        "columns": COLUMNS,
        "sha256": hashlib.sha256(text.encode()).hexdigest(),
        **meta,
    }
    atomic_write_text(root / "dataset.json", json.dumps(info, indent=2))
    return info


@dataclass
class Dataset:
    """A complete dataset, loaded: labels as arrays, images by path."""

    root: Path
    info: dict[str, Any]
    image_paths: list[Path]
    split: np.ndarray  # (N,) str
    sequence: np.ndarray  # (N,) int
    direction_index: np.ndarray  # (N,) int, -1 for none
    markers_gt_mm: np.ndarray  # (N, 3, 3)
    markers_label_mm: np.ndarray  # (N, 3, 3)
    pressure_kpa: np.ndarray  # (N, 4)
    lighting: np.ndarray  # (N,) str

    def __len__(self) -> int:
        return len(self.image_paths)

    @property
    def sha256(self) -> str:
        return str(self.info["sha256"])

    def markers(self, source: str) -> np.ndarray:
        """Marker labels from "label_images" (the paper's way) or "ground_truth"."""
        if source == "label_images":
            return self.markers_label_mm
        if source == "ground_truth":
            return self.markers_gt_mm
        raise ValueError(f"label source must be 'label_images' or 'ground_truth', got {source!r}")

    def load_image(self, i: int) -> np.ndarray:
        return read_image(self.image_paths[i])


def load_dataset(root: str | os.PathLike[str]) -> Dataset:
    """Open a complete dataset; a clear error for anything missing, partial or malformed."""
    root = Path(root)
    meta_path = root / "dataset.json"
    if not meta_path.exists():
        partial = (root / ".partial").exists()
        hint = "collection was interrupted; rerun the same `softfinger collect` command to resume" if partial else (
            "not a dataset folder"
        )
        raise DatasetError(f"{root}: no dataset.json, so the dataset is incomplete or absent ({hint})")
    info = read_json(meta_path, DatasetError)
    check_format(info, meta_path, FORMAT, VERSION, DatasetError)
    labels = root / "labels.csv"
    if not labels.exists():
        raise DatasetError(f"{labels} is missing although {meta_path} says the dataset is complete")
    text = labels.read_text()
    if hashlib.sha256(text.encode()).hexdigest() != info.get("sha256"):
        raise DatasetError(f"{labels} does not match the sha256 in {meta_path}: the file was changed or truncated")
    reader = csv.DictReader(io.StringIO(text))
    missing = [c for c in COLUMNS if c not in (reader.fieldnames or [])]
    if missing:
        raise DatasetError(f"{labels} lacks the columns {missing}")
    rows = list(reader)
    if len(rows) != info.get("n_samples"):
        raise DatasetError(f"{labels} has {len(rows)} rows, {meta_path} says {info.get('n_samples')}")
    paths = []
    for r in rows:
        p = root / r["image"]
        if not p.exists():
            raise DatasetError(f"image {p} listed in {labels} (sample {r['sample']}) is missing")
        paths.append(p)

    def floats(cols: list[str]) -> np.ndarray:
        try:
            return np.array([[float(r[c]) for c in cols] for r in rows], dtype=np.float64)
        except ValueError as exc:
            raise DatasetError(f"{labels}: a value in {cols} is not a number ({exc})") from exc

    n = len(rows)
    return Dataset(
        root=root,
        info=info,
        image_paths=paths,
        split=np.array([r["split"] for r in rows]),
        sequence=np.array([int(r["sequence"]) for r in rows], dtype=np.int64),
        direction_index=np.array([int(r["direction_index"]) for r in rows], dtype=np.int64),
        markers_gt_mm=floats(GT_COLUMNS).reshape(n, 3, 3),
        markers_label_mm=floats(LABEL_COLUMNS).reshape(n, 3, 3),
        pressure_kpa=floats(PRESSURE_COLUMNS).reshape(n, 4),
        lighting=np.array([r["lighting"] for r in rows]),
    )


def concat_datasets(parts: Sequence[Dataset]) -> Dataset:
    """Several complete datasets as one, in the given order: each keeps its own train/test
    split; sequence numbers are offset so that no two parts share one. The combination's
    sha256 is that of its parts' sha256s, one per line, so a training run on it resumes
    only on the same parts in the same order; `info["parts"]` names each part."""
    parts = list(parts)
    if not parts:
        raise ValueError("concat_datasets needs at least one dataset, got none")
    if len(parts) == 1:
        return parts[0]
    shas = [p.sha256 for p in parts]
    twice = sorted({str(p.root) for p in parts if shas.count(p.sha256) > 1})
    if twice:
        raise ValueError(f"concat_datasets got the same dataset more than once ({', '.join(twice)}): "
                         f"each part must be a different dataset")
    offsets = np.cumsum([0] + [int(p.sequence.max()) + 1 if len(p) else 0 for p in parts[:-1]])
    info = {
        "format": FORMAT,
        "version": VERSION,
        "n_samples": sum(len(p) for p in parts),
        "sha256": hashlib.sha256("\n".join(p.sha256 for p in parts).encode()).hexdigest(),
        "collect_config": [p.info.get("collect_config") for p in parts],
        "finger_configs": [f for p in parts for f in (p.info.get("finger_configs") or [p.info.get("finger_config")])],
        "parts": [{"root": str(p.root), "sha256": p.sha256, "n_samples": len(p)} for p in parts],
    }
    return Dataset(
        root=Path(" + ".join(str(p.root) for p in parts)),
        info=info,
        image_paths=[path for p in parts for path in p.image_paths],
        split=np.concatenate([p.split for p in parts]),
        sequence=np.concatenate([p.sequence + off for p, off in zip(parts, offsets)]),
        direction_index=np.concatenate([p.direction_index for p in parts]),
        markers_gt_mm=np.concatenate([p.markers_gt_mm for p in parts]),
        markers_label_mm=np.concatenate([p.markers_label_mm for p in parts]),
        pressure_kpa=np.concatenate([p.pressure_kpa for p in parts]),
        lighting=np.concatenate([p.lighting for p in parts]),
    )
