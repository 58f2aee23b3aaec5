"""Writing files so that a crash never leaves a half-written file under its final name.

Every artefact the project writes (dataset images and tables, checkpoints, model
files, contact sheets, run configs) goes through these: the bytes land in a hidden
temporary file beside the target, are flushed to disk, and are renamed over the
target in one step (`os.replace` is atomic on POSIX and Windows).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import cv2
import numpy as np


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write `data` to `path` atomically, creating its folder. Returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return path


def atomic_write_text(path: str | os.PathLike[str], text: str) -> Path:
    return atomic_write_bytes(path, text.encode())


def atomic_write_json(path: str | os.PathLike[str], obj: Any) -> Path:
    return atomic_write_text(path, json.dumps(obj, indent=2) + "\n")


def encode_png(image_rgb: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(np.ascontiguousarray(image_rgb), cv2.COLOR_RGB2BGR))
    if not ok:
        raise OSError(f"could not encode an image of shape {np.shape(image_rgb)} as PNG")
    return buf.tobytes()


def write_png(path: str | os.PathLike[str], image_rgb: np.ndarray) -> Path:
    """Write an RGB uint8 image as PNG, atomically."""
    return atomic_write_bytes(path, encode_png(image_rgb))


def save_figure(fig: Any, path: str | os.PathLike[str], dpi: int = 110) -> Path:
    """A matplotlib figure as PNG, laid out tight, written atomically; the figure is closed."""
    import io

    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.tight_layout()
    fig.savefig(buf, format="png", dpi=dpi)
    plt.close(fig)
    return atomic_write_bytes(path, buf.getvalue())


def read_png(path: str | os.PathLike[str]) -> np.ndarray | None:
    """An RGB image from a file, or None if it is missing or not an image."""
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    return None if img is None else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
