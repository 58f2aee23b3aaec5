"""Weights on disk: a state_dict (`model.pt`) and its JSON metadata (`model.json`) beside it.

Loading uses `torch.load(weights_only=True)`, which unpickles tensors and plain
containers only, and checks the weights against the metadata and the network they
claim to be, with an error that says what does not match.
"""

from __future__ import annotations

import io
import json
import os
from pathlib import Path
from typing import Any

import torch

from .files import atomic_write_bytes, atomic_write_text
from .directions import DIRECTIONS
from .model import BendingNet, NetConfig

REQUIRED_METADATA = ("method", "input_channels", "input_hw", "marker_scale_mm", "class_names", "net_config")


class CheckpointError(ValueError):
    """A checkpoint is missing, malformed, or does not match what it says it is."""


def save_weights(net: BendingNet, metadata: dict[str, Any], path: str | os.PathLike[str]) -> Path:
    """Write `path` (state_dict) and `path` with .json (metadata), each atomically."""
    path = Path(path)
    bad = [k for k, v in net.state_dict().items() if not bool(torch.isfinite(v).all())]
    if bad:
        raise CheckpointError(f"refusing to save {path}: {bad} hold NaN or infinite weights (training diverged)")
    buf = io.BytesIO()
    torch.save({k: v.detach().cpu().contiguous() for k, v in net.state_dict().items()}, buf)
    atomic_write_bytes(path, buf.getvalue())
    atomic_write_text(path.with_suffix(".json"), json.dumps(metadata, indent=2))
    return path


def load_weights(path: str | os.PathLike[str]) -> tuple[BendingNet, dict[str, Any]]:
    """The network and metadata stored at `path` (a .pt with its .json beside it)."""
    path = Path(path)
    meta_path = path.with_suffix(".json")
    for p in (path, meta_path):
        if not p.exists():
            raise CheckpointError(f"checkpoint file {p} is missing (a checkpoint is a .pt with its .json metadata beside it)")
    try:
        meta = json.loads(meta_path.read_text())
    except json.JSONDecodeError as exc:
        raise CheckpointError(f"{meta_path} is not valid JSON: {exc}") from exc
    missing = [k for k in REQUIRED_METADATA if k not in meta]
    if missing:
        raise CheckpointError(f"{meta_path} lacks {missing}; expected the metadata written by perception.train")
    if meta["method"] not in ("A", "B"):
        raise CheckpointError(f"{meta_path}: method {meta['method']!r}, expected 'A' or 'B'")
    if list(meta["class_names"]) != list(DIRECTIONS):
        raise CheckpointError(f"{meta_path}: class names {meta['class_names']}, expected {list(DIRECTIONS)}")
    want_channels = 3 if meta["method"] == "A" else 1
    if meta["input_channels"] != want_channels:
        raise CheckpointError(f"{meta_path}: method {meta['method']} takes {want_channels} channels, metadata says {meta['input_channels']}")
    try:
        net_cfg = meta["net_config"]
        net = BendingNet(NetConfig(in_channels=net_cfg["in_channels"], input_hw=tuple(net_cfg["input_hw"]),
                                   channels=tuple(net_cfg["channels"]), hidden=net_cfg["hidden"],
                                   uncertainty=bool(net_cfg.get("uncertainty", False)),
                                   pressure_input=bool(net_cfg.get("pressure_input", False))))
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{meta_path}: net_config {meta.get('net_config')!r} does not describe a BendingNet ({exc})") from exc
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # unpickling refused or file corrupt
        raise CheckpointError(f"{path} is not a plain state_dict that torch.load(weights_only=True) accepts: {exc}") from exc
    if not isinstance(state, dict):
        raise CheckpointError(f"{path} holds a {type(state).__name__}, expected a state_dict")
    if net.fusion is not None:
        from .model import CHAMBERS, PRESSURE_SCALE_KPA

        spec = meta.get("pressure_input") or {}
        if spec.get("chambers") != list(CHAMBERS) or spec.get("scale_kpa") != PRESSURE_SCALE_KPA:
            raise CheckpointError(f"{meta_path}: the network reads chamber pressures, but its metadata says "
                                  f"{meta.get('pressure_input')!r}; expected chambers {list(CHAMBERS)} "
                                  f"in units of {PRESSURE_SCALE_KPA} kPa")
    expected = net.state_dict()
    if set(state) != set(expected):
        raise CheckpointError(
            f"{path} does not match its metadata's network: missing {sorted(set(expected) - set(state))}, "
            f"unexpected {sorted(set(state) - set(expected))}"
        )
    for k, v in state.items():
        if tuple(v.shape) != tuple(expected[k].shape):
            raise CheckpointError(f"{path}: {k} has shape {tuple(v.shape)}, the network expects {tuple(expected[k].shape)}")
        if not bool(torch.isfinite(v).all()):
            raise CheckpointError(f"{path}: {k} holds NaN or infinite weights (a diverged training run); retrain it")
    net.load_state_dict(state)
    return net.eval(), meta
