"""Write the shipped model folder of the default finger, ``softfinger_env/models/softfinger/``:
``finger.xml``, ``scene.xml`` (which includes it), ``stage_grid.png`` (the stage's grid
texture) and ``softfinger.png``, the picture in the folder's README. A test fails when the XML drifts from the generator. Regenerate
after a change to the model:

    python -m softfinger_env.datagen.model_files
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from perception.files import atomic_write_bytes, atomic_write_text, encode_png

from ..sim.config import FingerConfig
from ..sim.mjcf import FINGER_FILE, MODEL_DIR, STAGE_TEXTURE_FILE, build_finger_xml, build_scene_xml, stage_grid_png


def write_model_files(directory: Path = MODEL_DIR, config: FingerConfig | None = None) -> list[Path]:
    """Write finger.xml, scene.xml and the stage's texture of `config` (default: the paper's finger) to `directory`."""
    return [
        atomic_write_text(Path(directory) / FINGER_FILE, build_finger_xml(config) + "\n"),
        atomic_write_text(Path(directory) / "scene.xml", build_scene_xml(config) + "\n"),
        atomic_write_bytes(Path(directory) / STAGE_TEXTURE_FILE, stage_grid_png()),
    ]


PICTURE_POSES_KPA = ((0.0, 0.0, 0.0, 0.0), (60.0, 0.0, 0.0, 0.0), (0.0, 0.0, 100.0, 0.0), (70.0, 0.0, 0.0, 70.0))


def write_model_picture(directory: Path = MODEL_DIR, config: FingerConfig | None = None) -> Path:
    """The overview camera's view of the finger at rest, half up, full left and up+right,
    side by side: the picture of the model folder's README."""
    from ..sim.finger import SETTLE_S, FingerSim

    tiles = []
    with FingerSim(config) as sim:
        for pressure in PICTURE_POSES_KPA:
            sim.reset(seed=0)
            sim.settle_at(np.array(pressure), SETTLE_S)
            tiles.append(sim.render_overview(400, 300))
    return atomic_write_bytes(Path(directory) / "softfinger.png", encode_png(np.concatenate(tiles, axis=1)))


if __name__ == "__main__":
    for written in (*write_model_files(), write_model_picture()):
        print(written)
