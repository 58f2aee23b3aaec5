"""Writing files so that a crash never leaves a half-written file under its final name.

Every artefact the project writes (dataset images and tables, checkpoints, model
files, contact sheets, run configs) goes through these: the bytes land in a hidden
temporary file beside the target, are flushed to disk, and are renamed over the
target in one step (`os.replace` is atomic on POSIX and Windows).
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
from pathlib import Path
from typing import Any, BinaryIO, Iterator

import cv2
import numpy as np


@contextlib.contextmanager
def atomic_file(path: str | os.PathLike[str]) -> Iterator[BinaryIO]:
    """A binary file to write `path` through, atomically: it lands under its final name,
    flushed to disk, only when the block ends without an exception (otherwise it is
    removed). The temporary file beside it gets a fresh random name and is created
    exclusively without following links (O_EXCL | O_NOFOLLOW), so a link planted under
    a temporary name in a folder someone sent you cannot redirect the write; its mode is
    0666 less the process's umask at that moment, as a plain `open` gives. `path`'s
    folder is made."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_BINARY", 0)
    while True:
        tmp = path.with_name(f".{path.name}.{secrets.token_hex(8)}.tmp")
        try:
            fd = os.open(tmp, flags, 0o666)
            break
        except FileExistsError:  # a name taken (by chance, or planted): draw another
            continue
    try:
        with os.fdopen(fd, "wb") as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def remove_stale_temporaries(folder: str | os.PathLike[str], name_glob: str = "*") -> int:
    """Remove the temporary files `atomic_file` left in `folder` for names matching
    `name_glob` when a process was killed mid-write (SIGKILL leaves no chance to clean
    up); returns how many. Call it where no other process writes those names."""
    n = 0
    for p in Path(folder).glob(f".{name_glob}.*.tmp"):
        if p.is_file() and not p.is_symlink():
            p.unlink(missing_ok=True)
            n += 1
    return n


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write `data` to `path` atomically (`atomic_file`), creating its folder. Returns the path."""
    with atomic_file(path) as f:
        f.write(data)
    return Path(path)


def atomic_write_text(path: str | os.PathLike[str], text: str) -> Path:
    return atomic_write_bytes(path, text.encode())


def atomic_write_json(path: str | os.PathLike[str], obj: Any) -> Path:
    return atomic_write_text(path, json.dumps(obj, indent=2) + "\n")


def read_json(path: str | os.PathLike[str], error: type[Exception]) -> Any:
    """The JSON in `path`, or `error` naming the file and what is wrong with it."""
    try:
        return json.loads(Path(path).read_text())
    except json.JSONDecodeError as exc:
        raise error(f"{path}: not valid JSON ({exc})") from exc


def check_format(meta: dict[str, Any], path: str | os.PathLike[str], fmt: str, version: int, error: type[Exception]) -> None:
    """Refuse metadata (read from `path`) that is not `fmt` at `version`, naming both."""
    if meta.get("format") != fmt or meta.get("version") != version:
        raise error(f"{path}: format {meta.get('format')!r} version {meta.get('version')!r}; expected {fmt!r} version {version}")


def resolve_shipped(name_or_path: str | os.PathLike[str], shipped: tuple[str, ...], folder: Path, file_in_run: str,
                    error: type[Exception], what: str) -> Path:
    """The file of a shipped name (`folder`/<name>.pt) or of a path: a file, or a run folder
    holding `file_in_run`; `error` naming the path and the choices when there is none."""
    s = str(name_or_path)
    if s in shipped:
        return folder / f"{s}.pt"
    p = Path(s)
    if p.is_dir():
        p = p / file_in_run
    if not p.exists():
        raise error(f"no {what} at {p}: give one of {shipped}, a {file_in_run}, or a run folder holding one")
    return p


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
