"""Argument checks shared by the controllers and wrappers: one rule, one message."""

from __future__ import annotations

import numbers
from typing import Any

import numpy as np


def _real(value: Any) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool) and bool(np.isfinite(value))


def positive(name: str, value: Any, high: float | None = None, unit: str = "") -> float:
    """`value` as a float in (0, `high`] (no upper bound for None), or a ValueError that
    names it and the range (a string, a bool or NaN included)."""
    if not (_real(value) and value > 0) or (high is not None and value > high):
        want = "a finite number > 0" if high is None else f"in (0, {high:g}]"
        raise ValueError(f"{name} must be {want}{f' ({unit})' if unit else ''}, got {value!r}")
    return float(value)


def non_negative(name: str, value: Any, unit: str = "") -> float:
    """`value` as a finite float >= 0, or a ValueError that names it (as `positive`)."""
    if not (_real(value) and value >= 0):
        raise ValueError(f"{name} must be a finite number >= 0{f' ({unit})' if unit else ''}, got {value!r}")
    return float(value)
