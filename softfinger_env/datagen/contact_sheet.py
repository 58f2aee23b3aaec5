"""A contact sheet of the simulated finger: embedded and label views of characteristic bends."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from perception.files import atomic_write_bytes, atomic_write_json, encode_png

from ..sim.config import CHAMBERS, FingerConfig
from ..sim.finger import SETTLE_S, FingerSim


def characteristic_poses(max_kpa: float) -> list[tuple[str, np.ndarray]]:
    """Rest, each direction at half and full pressure, and a diagonal (up + right, full)."""
    poses = [("rest", np.zeros(4))]
    for k, name in enumerate(CHAMBERS):
        for frac, tag in ((0.5, "half"), (1.0, "full")):
            p = np.zeros(4)
            p[k] = frac * max_kpa
            poses.append((f"{name} {tag}", p))
    diag = np.zeros(4)
    diag[CHAMBERS.index("up")] = diag[CHAMBERS.index("right")] = max_kpa
    poses.append(("up+right full", diag))
    return poses


def _caption(tile: np.ndarray, text: str) -> np.ndarray:
    band = np.zeros((22, tile.shape[1], 3), np.uint8)
    cv2.putText(band, text, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return np.concatenate([band, tile], axis=0)


def make_contact_sheet(out_dir: str | os.PathLike[str], config: FingerConfig | None = None, tile_width: int = 320) -> Path:
    """Simulate the characteristic poses and write `contact_sheet.png` and `poses.json` to `out_dir`.

    Rows are poses; columns the embedded camera (640x480), the CNN's 224x115 input,
    and the side and front label views. Returns the PNG's path.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows, records = [], []
    with FingerSim(config) as sim:
        sim.reset(seed=0)
        tile_h = int(round(tile_width * 3 / 4))
        for name, pressure in characteristic_poses(sim.max_pressure_kpa):
            sim.reset(seed=0)
            sim.set_pressure_command(pressure)
            sim.advance(SETTLE_S)
            gt = sim.ground_truth()
            views = {
                "embedded 640x480": sim.render_embedded(),
                "CNN input 224x115": sim.render_embedded_cnn(),
                "label side (y-z)": sim.render_label("side"),
                "label front (x-z)": sim.render_label("front"),
            }
            tiles = []
            for title, img in views.items():
                scale = min(tile_width / img.shape[1], tile_h / img.shape[0])
                small = cv2.resize(img, (int(img.shape[1] * scale), int(img.shape[0] * scale)), interpolation=cv2.INTER_AREA)
                tile = np.zeros((tile_h, tile_width, 3), np.uint8)
                y0 = (tile_h - small.shape[0]) // 2
                x0 = (tile_width - small.shape[1]) // 2
                tile[y0 : y0 + small.shape[0], x0 : x0 + small.shape[1]] = small
                tiles.append(_caption(tile, f"{name}: {title}"))
            rows.append(np.concatenate(tiles, axis=1))
            records.append(
                {
                    "pose": name,
                    "pressure_kpa": pressure.tolist(),
                    "bend_angle_deg": float(np.degrees(gt.bend_angle_rad)),
                    "bend_direction_deg": float(np.degrees(gt.bend_direction_rad)),
                    "direction": gt.direction,
                    "markers_mm": gt.markers_mm.round(3).tolist(),
                }
            )
        config_dict = sim.config.to_dict()
    sheet = np.concatenate(rows, axis=0)
    path = atomic_write_bytes(out / "contact_sheet.png", encode_png(sheet))
    atomic_write_json(out / "poses.json", {"poses": records, "config": config_dict})
    return path
